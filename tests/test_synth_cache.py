"""occmodel.data.cache.embedded_dataroot: where the embedded dataset lives and how it is made.

The real generator makes 10 x 20 keyframes (minutes); here it is swapped for a 1 x 1 one so the
folder logic is tested in a second.
"""

from __future__ import annotations

import pytest

from occmodel.data import cache
from occmodel.data.synth import GENERATOR_VERSION
from occmodel.data.synth import generate as real_generate


@pytest.fixture
def calls(monkeypatch):
    made = []

    def tiny(out, scenes, frames, seed, progress):
        made.append((scenes, frames, seed))
        return real_generate(out, scenes=1, frames=1, seed=seed, progress=False, workers=1)

    monkeypatch.setattr(cache, "generate", tiny)
    return made


def test_generated_once_under_the_xdg_cache_keyed_by_version(tmp_path, monkeypatch, calls):
    monkeypatch.delenv("OCCVIZ_DATA_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    root = cache.embedded_dataroot(progress=False)
    assert root == tmp_path / "occviz" / f"synth-v{GENERATOR_VERSION}"
    assert (root / "annotations.json").is_file() and (root / "v1.0-mini" / "sample_data.json").is_file()
    assert calls == [(cache.DEFAULT_SCENES, cache.DEFAULT_FRAMES, cache.DEFAULT_SEED)]
    assert cache.embedded_dataroot(progress=False) == root
    assert len(calls) == 1  # reused, not regenerated
    assert [p.name for p in (tmp_path / "occviz").iterdir()] == [root.name]  # no temporary left


def test_env_var_overrides_the_folder(tmp_path, monkeypatch, calls):
    target = tmp_path / "mine"
    monkeypatch.setenv("OCCVIZ_DATA_DIR", str(target))
    assert cache.embedded_dataroot(progress=False) == target
    assert cache.is_complete(target)


def test_an_interrupted_generation_leaves_nothing_behind(tmp_path, monkeypatch):
    def dies(out, scenes, frames, seed, progress):
        (out / "v1.0-mini").mkdir()
        (out / "v1.0-mini" / "half.json").write_text("[]")
        raise KeyboardInterrupt

    monkeypatch.setattr(cache, "generate", dies)
    monkeypatch.setenv("OCCVIZ_DATA_DIR", str(tmp_path / "data"))
    with pytest.raises(KeyboardInterrupt):
        cache.embedded_dataroot(progress=False)
    assert list(tmp_path.iterdir()) == []


def test_a_foreign_non_empty_folder_is_not_overwritten(tmp_path, monkeypatch, calls):
    target = tmp_path / "data"
    target.mkdir()
    (target / "notes.txt").write_text("mine")
    monkeypatch.setenv("OCCVIZ_DATA_DIR", str(target))
    with pytest.raises(FileExistsError, match="complete synthetic dataset"):
        cache.embedded_dataroot(progress=False)
    assert calls == [] and (target / "notes.txt").read_text() == "mine"


def test_an_empty_folder_is_filled(tmp_path, monkeypatch, calls):
    target = tmp_path / "data"
    target.mkdir()
    monkeypatch.setenv("OCCVIZ_DATA_DIR", str(target))
    assert cache.embedded_dataroot(progress=False) == target and cache.is_complete(target)
