"""Inspection sessions: a version-controlled TOML file that says what to look at and how.

    name = "demo"                      # optional (default: the file name)
    description = "..."                # optional
    [data]
    source = "embedded"                # or "folder", with dataroot (and optional version, occ_root)
    [select]                           # exactly one of scenes / samples / worst / find
    scenes = ["scene-0001"]            # names or tokens, or "first" / "all"
    samples = ["<sample token>", ...]  # these keyframes, in this order (the rank timeline)
    find = "--has bus --within 20"     # the keyframes an `occviz find` query matches (docs/find.md)
    frames = 10                        # at most this many keyframes per scene (scenes only)
    worst = { split = "val", top = 8, by = "miou", night_only = true }   # by: miou | rayiou | mave | occscore | class:<name>
    [model]
    enabled = true
    checkpoint = "bundled"             # or a path
    pred = "predictions/val"           # or a folder of predictions instead of the model (either layout,
                                       # see README); a list of two compares them: ["a", "b"]
    pred_names = ["mine", "theirs"]    # optional labels of the pred folders
    device = "cpu"
    precision = "fp32"                 # or "bf16" (the model in bfloat16: faster on CPUs with AMX and on GPUs)
    region = "all"                     # evaluation region: all (Occ3D, the default) | front (within CAM_FRONT)
    [view]
    backend = "viser"                  # or "rerun"
    layers = ["camera", "pred", "errors"]   # layer names, or the groups "errors", "levels", "all"
    audit = ["missing", "unsupported"] # label-audit checks shown as audit/<check> layers (docs/audit.md)
    mask_mode = "all"                  # all | camera-visible | LiDAR-visible (pred, GT, errors)
    host = "127.0.0.1"
    port = 8080
    [output]
    dir = "recordings/demo"            # Rerun recordings go here
    [render]                           # optional: pictures or a video (occviz render) instead of a viewer
    out = "renders/demo.mp4"           # .mp4, .png (one keyframe) or a folder (a PNG per keyframe)
    view = "chase"                     # chase | top | orbit; or eye = [x, y, z], look_at = [x, y, z], fov = 60
    overlay = "lidar"                  # lidar | pred | errors | none
    mask = "none"                      # none | camera | lidar
    size = "1920x1080"
    fps = 2.0

Relative paths are relative to the working directory (sessions are run from the repository root).
With ``backend = "rerun"`` the recordings always carry the camera and LiDAR; ``layers`` picks the voxel
layers. The file is read as data (tomllib) and validated into a ``Session``; any unknown key or bad
value raises ``SessionError`` naming the key and the file.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from occmodel.classes import CLASS_NAMES, NUM_SEMANTIC
from occmodel.runtime.errors import DataError
from occmodel.eval.regions import DEFAULT_REGION
from occmodel.runtime.choices import Backend, Precision, Region, Split
from occviz.layers.frame import MASK_MODES
from occviz.layers.names import LAYER_GROUPS, LAYER_NAMES, known_layer

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - 3.10
    import tomli as tomllib



class SessionError(DataError):
    """A session file is missing, not TOML, or has an unknown key or a bad value."""


@dataclass(frozen=True)
class Worst:
    split: str = "val"
    top: int = 8
    by: str = "miou"
    night_only: bool = False


@dataclass(frozen=True)
class Render:
    """A session's [render] section: ``occviz render``'s options."""

    out: Path
    view: str = "chase"
    eye: tuple[float, ...] | None = None
    look_at: tuple[float, ...] | None = None
    fov: float | None = None
    overlay: str = "lidar"
    mask: str = "none"
    size: str = "1920x1080"
    fps: float | None = None


@dataclass(frozen=True)
class Session:
    path: str  # as the caller gave it (messages name it so)
    name: str
    description: str = ""
    dataroot: Path | None = None  # None = the embedded dataset
    version: str | None = None
    occ_root: Path | None = None
    scenes: tuple[str, ...] | str | None = None  # names/tokens, or "first" / "all"
    samples: tuple[str, ...] | None = None
    worst: Worst | None = None
    find: str | None = None  # an occviz find query (its options as text)
    frames: int | None = None
    model: bool = True
    checkpoint: Path | None = None  # None = the bundled checkpoint
    pred: tuple[Path, ...] | None = None  # prediction folders instead of the model (two: a comparison)
    pred_names: tuple[str, ...] | None = None
    device: str = "cpu"
    precision: str = "fp32"
    region: str = DEFAULT_REGION
    backend: str = "viser"
    layers: tuple[str, ...] | None = None  # None = the backend's default
    audit: tuple[str, ...] | None = None  # label-audit checks whose flagged voxels are shown (occmodel.eval.audit)
    mask_mode: str = "all"
    host: str = "127.0.0.1"
    port: int = 8080
    out_dir: Path = field(default_factory=lambda: Path("recordings"))
    render: Render | None = None  # [render]: pictures or a video instead of a viewer

    def with_overrides(self, **kw: Any) -> "Session":
        """A copy with the non-None keyword values replaced (command-line overrides), re-validated."""
        kw = {k: v for k, v in kw.items() if v is not None}
        if "checkpoint" in kw and "pred" not in kw:
            kw["pred"], kw["pred_names"] = None, None  # --checkpoint asks for a model, not the session's folders
        if "pred" in kw and "checkpoint" not in kw:
            kw["checkpoint"] = None
        top = kw.pop("top", None)
        s = replace(self, **kw)
        if top is not None:
            if s.worst is None:
                raise SessionError(f"{self.path}: --top applies to [select] worst, which this session does not use")
            s = replace(s, worst=replace(s.worst, top=top))
        _check(s)
        return s


# --- reading and validating ------------------------------------------------------------------------
SCHEMA: dict[str, dict[str, type | tuple]] = {
    "": {"name": str, "description": str},
    "data": {"source": str, "dataroot": str, "version": str, "occ_root": str},
    "select": {"scenes": (list, str), "samples": list, "frames": int, "worst": dict, "find": str},
    "select.worst": {"split": str, "top": int, "by": str, "night_only": bool},
    "model": {"enabled": bool, "checkpoint": str, "pred": (str, list), "pred_names": list, "device": str, "precision": str,
              "region": str},
    "view": {"backend": str, "layers": list, "audit": list, "mask_mode": str, "host": str, "port": int},
    "output": {"dir": str},
    "render": {"out": str, "view": str, "eye": list, "look_at": list, "fov": (int, float), "overlay": str, "mask": str,
               "size": str, "fps": (int, float)},
}
_TYPE_NAMES = {str: "a string", int: "an integer", float: "a number", bool: "true or false", list: "a list", dict: "a table"}


def _check_keys(path: str, section: str, table: dict) -> None:
    known = SCHEMA[section]
    for key, value in table.items():
        full = f"{section}.{key}" if section else key
        if key not in known:
            if not section and key in SCHEMA:
                continue  # a section table
            where = f"[{section}]" if section else "the top level"
            raise SessionError(f"{path}: unknown key {full!r} in {where} (known: {', '.join(sorted(known))})")
        types = known[key] if isinstance(known[key], tuple) else (known[key],)
        ok = any(isinstance(value, t) and not (t is int and isinstance(value, bool)) for t in types)
        if not ok:
            want = " or ".join(_TYPE_NAMES[t] for t in types)
            raise SessionError(f"{path}: {full} = {value!r} must be {want}")


def _one_of(path: str, key: str, value, allowed) -> None:
    if value not in allowed:
        raise SessionError(f"{path}: {key} = {value!r} is not one of {', '.join(map(str, allowed))}")


def _strings(path: str, key: str, values: list) -> tuple[str, ...]:
    if not values or not all(isinstance(v, str) and v for v in values):
        raise SessionError(f"{path}: {key} must be a non-empty list of non-empty strings")
    return tuple(values)


def parse_session(text: str, path: str = "<session>") -> Session:
    """TOML text -> validated Session; ``path`` is how messages name the file."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SessionError(f"{path}: not valid TOML ({e})") from None
    _check_keys(path, "", doc)
    for section in ("data", "select", "model", "view", "output", "render"):
        if section in doc and not isinstance(doc[section], dict):
            raise SessionError(f"{path}: {section} must be a table ([{section}])")
        _check_keys(path, section, doc.get(section, {}))
    data, select, model, view, output = (doc.get(k, {}) for k in ("data", "select", "model", "view", "output"))

    kw: dict[str, Any] = {"path": path, "name": doc.get("name", Path(path).stem), "description": doc.get("description", "")}
    source = data.get("source", "embedded")
    _one_of(path, "data.source", source, ("embedded", "folder"))
    if source == "folder":
        if "dataroot" not in data:
            raise SessionError(f"{path}: data.source = 'folder' needs data.dataroot (the nuScenes root)")
        kw["dataroot"] = Path(data["dataroot"])
    elif "dataroot" in data or "occ_root" in data:
        raise SessionError(f"{path}: data.dataroot / data.occ_root need data.source = 'folder'")
    kw["version"] = data.get("version")
    kw["occ_root"] = Path(data["occ_root"]) if "occ_root" in data else None

    chosen = [k for k in ("scenes", "samples", "worst", "find") if k in select]
    if len(chosen) != 1:
        raise SessionError(f"{path}: [select] needs exactly one of scenes, samples, worst, find (found {', '.join(chosen) or 'none'})")
    if "scenes" in select:
        sc = select["scenes"]
        if isinstance(sc, str):
            _one_of(path, "select.scenes", sc, ("first", "all"))
            kw["scenes"] = sc
        else:
            kw["scenes"] = _strings(path, "select.scenes", sc)
    if "samples" in select:
        kw["samples"] = _strings(path, "select.samples", select["samples"])
    if "worst" in select:
        _check_keys(path, "select.worst", select["worst"])
        kw["worst"] = Worst(**select["worst"])
    if "find" in select:
        from occmodel.pipeline.query import parse_query

        try:
            parse_query(select["find"], "select.find")
        except DataError as e:
            raise SessionError(f"{path}: {e}") from None
        kw["find"] = select["find"]
    if "frames" in select:
        kw["frames"] = select["frames"]

    kw["model"] = model.get("enabled", True)
    ck = model.get("checkpoint", "bundled")
    kw["checkpoint"] = None if ck == "bundled" else Path(ck)
    if "pred" in model:
        if "checkpoint" in model:
            raise SessionError(f"{path}: model.pred and model.checkpoint: give one (folders of predictions, or a model to run)")
        preds = [model["pred"]] if isinstance(model["pred"], str) else model["pred"]
        kw["pred"] = tuple(Path(p) for p in _strings(path, "model.pred", preds))
    if "pred_names" in model:
        kw["pred_names"] = _strings(path, "model.pred_names", model["pred_names"])
    kw["device"] = model.get("device", "cpu")
    kw["precision"] = model.get("precision", "fp32")
    kw["region"] = model.get("region", DEFAULT_REGION)

    kw["backend"] = view.get("backend", "viser")
    kw["layers"] = _strings(path, "view.layers", view["layers"]) if "layers" in view else None
    if "audit" in view:
        from occmodel.eval.audit import CHECKS

        kw["audit"] = _strings(path, "view.audit", view["audit"])
        for check in kw["audit"]:
            _one_of(path, "view.audit", check, CHECKS)
    for k in ("mask_mode", "host", "port"):
        if k in view:
            kw[k] = view[k]
    if "dir" in output:
        kw["out_dir"] = Path(output["dir"])
    if "render" in doc:
        kw["render"] = _render_section(path, doc["render"])
    s = Session(**kw)
    _check(s)
    return s


def _render_section(path: str, r: dict) -> Render:
    """[render] -> Render; the options are checked as ``occviz render`` checks them (one line naming the key)."""
    from occviz.pipeline.render import MASKS
    from occviz.sinks.render import camera_spec, parse_size
    from occviz.sinks.render.sink import OVERLAYS

    if "out" not in r:
        raise SessionError(f"{path}: [render] needs out (a .mp4, a .png or a folder)")
    kw: dict[str, Any] = {"out": Path(r["out"])}
    for key in ("eye", "look_at"):
        if key in r:
            v = r[key]
            if len(v) != 3 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
                raise SessionError(f"{path}: render.{key} = {v!r} must be three numbers [x, y, z] in metres (ego frame)")
            kw[key] = tuple(float(x) for x in v)
    for key in ("view", "overlay", "mask", "size"):
        if key in r:
            kw[key] = r[key]
    for key in ("fov", "fps"):
        if key in r:
            kw[key] = float(r[key])
    out = Render(**kw)
    _one_of(path, "render.overlay", out.overlay, OVERLAYS)
    _one_of(path, "render.mask", out.mask, tuple(MASKS))
    if out.fps is not None and out.fps <= 0:
        raise SessionError(f"{path}: render.fps = {out.fps} must be positive")
    try:
        camera_spec(out.view, out.eye, out.look_at, out.fov)
        parse_size(out.size, even=out.out.suffix.lower() == ".mp4")
    except DataError as e:
        raise SessionError(f"{path}: [render] {e}") from None
    return out


def _check(s: Session) -> None:
    """Value rules that hold after reading and after command-line overrides."""
    p = s.path
    _one_of(p, "view.backend", s.backend, Backend.values())
    _one_of(p, "view.mask_mode", s.mask_mode, MASK_MODES)
    _one_of(p, "model.region", s.region, Region.values())
    _one_of(p, "model.precision", s.precision, Precision.values())
    if s.precision != "fp32" and (s.pred is not None or not s.model):
        raise SessionError(f"{p}: model.precision sets the model the session runs; with "
                           f"{'model.pred' if s.pred is not None else 'model.enabled = false'} none runs")
    if not 0 <= s.port <= 65535:
        raise SessionError(f"{p}: view.port = {s.port} must be 0..65535")
    if s.frames is not None and s.frames < 1:
        raise SessionError(f"{p}: select.frames = {s.frames} must be at least 1")
    for layer in s.layers or ():
        if not known_layer(layer):
            raise SessionError(f"{p}: view.layers has unknown layer {layer!r} (layers: {', '.join(LAYER_NAMES)}, "
                               f"levels/<k>/generated|kept|pruned, errors/fn/not_generated|pruned/<k>|head_free, compare/<set>, or the groups {', '.join(LAYER_GROUPS)})")
    if s.pred is not None:
        if not s.model:
            raise SessionError(f"{p}: model.pred needs model.enabled = true (predictions are the model's layers)")
        if len(s.pred) > 2:
            raise SessionError(f"{p}: model.pred lists {len(s.pred)} folders; compare at most two")
    if s.pred_names is not None and len(s.pred_names) > len(s.pred or ()):
        raise SessionError(f"{p}: model.pred_names has {len(s.pred_names)} names for {len(s.pred or ())} model.pred folders")
    if s.worst is not None:
        w = s.worst
        _one_of(p, "select.worst.split", w.split, Split.values())
        if w.top < 1:
            raise SessionError(f"{p}: select.worst.top = {w.top} must be at least 1")
        if not (w.by in ("miou", "rayiou", "mave", "occscore") or (w.by.startswith("class:") and w.by[6:] in CLASS_NAMES[:NUM_SEMANTIC])):
            raise SessionError(f"{p}: select.worst.by = {w.by!r} must be miou, rayiou or class:<name> (e.g. class:car), or with OpenOcc v2 ground truth mave or occscore")
        if not s.model:
            raise SessionError(f"{p}: select.worst ranks frames by the model's IoU; it needs model.enabled = true")
        if s.frames is not None:
            raise SessionError(f"{p}: select.frames applies to scenes, not to worst (use worst.top)")
    if s.find is not None and s.frames is not None:
        raise SessionError(f"{p}: select.frames applies to scenes, not to find (use --limit N in the query)")
    if s.samples is not None and s.frames is not None and s.backend == "rerun":
        raise SessionError(f"{p}: select.frames does not apply to a list of samples recorded with rerun (each sample is one frame)")
    if s.backend == "viser" and s.render is None:
        one = (isinstance(s.scenes, tuple) and len(s.scenes) == 1) or s.scenes == "first" or (s.samples is not None and len(s.samples) == 1) \
            or s.find is not None  # the page opens the first match's scene, the query in its find box
        if not one:
            raise SessionError(f"{p}: the viser backend shows one scene: select one scene (or 'first') or one sample, "
                               "or use view.backend = 'rerun' to record several")


def load_session(path: str | Path) -> Session:
    p = Path(path)
    if not p.is_file():
        raise SessionError(f"{path}: session file not found")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SessionError(f"{path}: cannot be read ({e})") from None
    return parse_session(text, str(path))


# --- running -----------------------------------------------------------------------------------------
def run_session(s: Session, out=None, block: bool = True):
    """Run a session. Rerun: write its recordings under ``s.out_dir`` and return the written paths.
    Viser: serve the page; with ``block`` until Ctrl-C, else return the running ``ViserApp``."""
    from rich.console import Console

    from occviz.pipeline import ranking as failures
    from occviz.pipeline.export import export_scenes
    from occviz.layers.names import layer_predicate
    from occviz.sinks.filtered import FilteredSink
    from occmodel.data.dataroot import open_dataset
    from occmodel.pipeline.frames import unknown_tokens
    from occviz.pipeline.sources import open_sources

    out = out or Console()
    ds = open_dataset(s.dataroot, s.version, s.occ_root)
    predictor = open_sources(not s.model, s.checkpoint if s.pred is None else None, s.device, s.pred or (),
                             s.pred_names or (), s.precision) or None
    for src in predictor or []:
        if src.kind == "directory":
            unknown = unknown_tokens(ds, src)
            out.print(f"{src.dir.describe()}" + (f"; {len(unknown)} sample tokens the dataset does not know (ignored)" if unknown else ""))

    if s.find is not None:
        s = replace(s, samples=session_matches(s, ds, predictor))

    if s.render is not None:
        return [render_session(s, ds, predictor, out)]

    if s.backend == "viser":
        from occviz.pipeline.show import serve_viser

        if s.samples is not None:
            scene, start = ds.resolve(s.samples[0])
        else:
            scene, start = ds.resolve(None if s.scenes == "first" else s.scenes[0])
        stop = None if s.frames is None else start + s.frames
        if s.find is not None:  # the whole scene of the first match, the query in the find box
            start, stop = 0, None
        return serve_viser(ds, scene, start, stop, predictor, out, region=s.region, host=s.host, port=s.port,
                           layers=s.layers, mask_mode=s.mask_mode, label=f"session {s.name}: ", block=block,
                           find=s.find, initial=ds.resolve(s.samples[0])[1] if s.find is not None else None,
                           audit=s.audit)

    keep = layer_predicate(s.layers)

    def filtered(sink):  # the session's layers and mask mode, applied to what is recorded
        return FilteredSink(sink, keep, s.mask_mode, load_gt=lambda L: ds.occ.load(L.scene_name, L.sample_token))

    wrap = filtered if keep is not None or s.mask_mode != "all" else None

    from occviz.system.outputs import ensure_dir
    from occviz.system.safe_paths import output_file

    ensure_dir(s.out_dir, f"{s.path}: output.dir {s.out_dir}")  # a file or read-only folder: one line
    if s.scenes is not None:
        names = [] if s.scenes == "all" else [ds.scenes[0].name] if s.scenes == "first" else list(s.scenes)
        written = export_scenes(ds, names, s.out_dir, predictor, s.frames, s.region, wrap, audit=s.audit)
        paths = [p for _, p, _ in written]
    else:
        from occviz.pipeline.audit import audit_wrap, scene_audits

        path = output_file(s.out_dir, s.name, source=f"{s.path}: session name")
        if s.samples is not None:
            frames = failures.listed_frames(ds, list(s.samples))
            if s.audit:
                wrap = audit_wrap(scene_audits(ds, _scenes_of(frames), s.audit), wrap)
            summary = f"# {s.name}\n\n{s.description}\n\n" + "\n".join(f"{r.rank}. {r.scene} frame {r.index} `{r.sample_token}`" for r in frames)
            failures.write_ranked(ds, frames, summary, path, predictor, s.region, wrap, audit=bool(s.audit))
        else:
            w = s.worst
            ranking = failures.rank_split(ds, w.split, predictor, w.by, w.night_only, s.region, keep=w.top)
            out.print(failures.ranking_table(ranking, w.top))
            if s.audit:
                wrap = audit_wrap(scene_audits(ds, _scenes_of(ranking.worst(w.top)), s.audit), wrap)
            failures.write_worst(ds, ranking, w.top, path, predictor, s.region, wrap, audit=bool(s.audit))
        paths = [path]
    for p in paths:
        out.print(f"wrote {p}")
    if paths:
        out.print(f"open with: rerun {' '.join(map(str, paths))}")
    return paths


def session_matches(s: Session, ds, sources) -> tuple[str, ...]:
    """The sample tokens ``select.find`` matches, in the dataset's order (a SessionError when none does)."""
    from occmodel.pipeline.query import parse_query
    from occviz.pipeline.find import find

    found = find(ds, parse_query(s.find, "select.find"), sources, s.region)
    if not found.matches:
        raise SessionError(f"{s.path}: select.find {s.find!r} matches none of the {found.searched} keyframes")
    return tuple(m.sample_token for m in found.matches)


def matches_session(name: str, query: str, tokens: list[str], dataroot: Path | None = None, version: str | None = None,
                    occ_root: Path | None = None, pred: tuple[Path, ...] = (), checkpoint: Path | None = None,
                    model: bool = True) -> str:
    """A session file (TOML text) that records ``tokens`` (the matches of ``query``, in order) with Rerun, as
    ``occviz find --session`` writes it; :func:`parse_session` reads it back."""
    import json

    def q(v) -> str:  # a TOML basic string: JSON's escapes are TOML's
        return json.dumps(str(v))

    lines = [f"# The keyframes `occviz find {query}` matched, as one recording in match order (the `rank` timeline).",
             "# Run from the repository root:  occviz session FILE", f"name = {q(name)}", f"description = {q('find: ' + query)}", "",
             "[data]"]
    if dataroot is None:
        lines.append('source = "embedded"')
    else:
        lines += ['source = "folder"', f"dataroot = {q(dataroot)}"]
        lines += [f"version = {q(version)}"] if version else []
        lines += [f"occ_root = {q(occ_root)}"] if occ_root else []
    lines += ["", "[select]", "samples = [", *[f"    {q(t)}," for t in tokens], "]", "", "[model]"]
    if pred:
        lines.append("pred = [" + ", ".join(q(p) for p in pred) + "]")
    elif not model:
        lines.append("enabled = false")
    else:
        lines.append(f"checkpoint = {q(checkpoint) if checkpoint else q('bundled')}")
    lines += ["", "[view]", 'backend = "rerun"', 'layers = ["all"]', "", "[output]", f"dir = {q(Path('recordings') / name)}", ""]
    return "\n".join(lines)


def _scenes_of(frames) -> list[str]:
    """The scenes of ranked frames, each once, in order of first appearance (what their audit covers)."""
    return list(dict.fromkeys(f.scene for f in frames))


def render_session(s: Session, ds, sources, out) -> Path:
    """A session with [render]: its keyframes (scenes, samples or the worst N, in that order) drawn into
    ``render.out`` as ``occviz render`` draws them."""
    from occviz.pipeline import ranking as failures
    from occviz.pipeline.render import output_kind, render
    from occviz.pipeline.run import scene_items
    from occviz.sinks.render import camera_spec, parse_size

    r = s.render
    kind = output_kind(r.out)
    if s.scenes is not None:
        recs = list(ds.scenes) if s.scenes == "all" else [ds.scenes[0]] if s.scenes == "first" else [ds.scene(t) for t in s.scenes]
        items = [it for rec in recs for it in scene_items(ds, rec.token, 0, s.frames)]
    elif s.samples is not None:
        items = failures.ranked_items(failures.listed_frames(ds, list(s.samples)))
    else:
        w = s.worst
        ranking = failures.rank_split(ds, w.split, sources, w.by, w.night_only, s.region)
        out.print(failures.ranking_table(ranking, w.top))
        items = failures.ranked_items(ranking.worst(w.top))
    if kind == "png" and len(items) != 1:
        raise SessionError(f"{s.path}: render.out {r.out} is a .png (one keyframe) but the session selects {len(items)}; "
                           "give an .mp4 or a folder")
    audits = None
    if s.audit:
        from occviz.pipeline.audit import scene_audits

        audits = scene_audits(ds, list(dict.fromkeys(ds.resolve(it.sample_token)[0].token for it in items)), s.audit)
    stats = render(ds, s.name, items, r.out, sources, size=parse_size(r.size, even=kind == "mp4"), fps=r.fps,
                   camera=camera_spec(r.view, r.eye, r.look_at, r.fov), overlay=r.overlay, mask=r.mask, region=s.region,
                   audits=audits)
    from occmodel.runtime.console import count

    out.print(f"wrote {count(stats.frames, 'keyframe')} to {r.out}")
    return r.out
