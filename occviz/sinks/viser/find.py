"""The Viser page's find box: an ``occviz find`` query (its options as text, docs/find.md) over the loaded
dataset's content index, its matches in the page's scene as a list that jumps the frame slider to the one
picked. The page shows one scene; matches elsewhere are counted and named, for ``occviz scene``.

The content index is opened (built on first use, then cached) on a thread of its own at the first query,
so the page stays live while a large dataset is indexed. Score fields of ``--where`` (``miou``...) need a
prediction of every keyframe: the box refuses them and points to ``occviz find --pred``.
"""

from __future__ import annotations

import threading

from occmodel.runtime.errors import DataError

NONE = "(no matches)"


class FindPanel:
    """Built inside the app's GUI (``app.server.gui``); ``run(text)`` answers a query synchronously (tests)."""

    def __init__(self, app, initial: str = ""):
        self.app = app
        self._index = None
        self._lock = threading.Lock()
        self.matches: list[tuple[str, int]] = []  # (label, frame index) of the matches in the page's scene
        gui = app.server.gui
        with gui.add_folder("Find"):
            self.query = gui.add_text("query", initial_value=initial,
                                      hint="occviz find's options, e.g. --has bus --within 20 --in-view (docs/find.md)")
            self.button = gui.add_button("find", hint="the keyframes of this scene the query matches")
            self.status = gui.add_markdown("")
            self.results = gui.add_dropdown("matches", (NONE,), initial_value=NONE,
                                            hint="pick a match to show its frame")

        @self.button.on_click
        def _(_) -> None:
            self.button.disabled = True
            threading.Thread(target=self._run_from_page, name="occviz-find", daemon=True).start()

        self.results.on_update(lambda _: self.jump(self.results.value))
        if initial:
            threading.Thread(target=self._run_from_page, name="occviz-find", daemon=True).start()

    def _run_from_page(self) -> None:
        try:
            self.run(self.query.value)
        finally:
            self.button.disabled = False

    def index(self):
        from occmodel.pipeline.content import open_content

        with self._lock:
            if self._index is None:
                self.status.content = "indexing the dataset's content (first use; cached for next time) ..."
                self._index = open_content(self.app.ds, progress=None)
            return self._index

    def run(self, text: str) -> list[tuple[str, int]]:
        """Answer ``text``: fill the match list (and the status line) and return (label, frame index) per match
        in this scene. A bad query is said in the status line, in the words the command line would use."""
        from occmodel.data.keyframes import split_scene_names
        from occmodel.pipeline.query import parse_query, select

        try:
            q = parse_query(text, "find")
            if q.needs_scores:
                raise DataError(f"find {text!r}: --where {', '.join(c.field for c in q.where if c.needs_scores)} are scores of a "
                                "prediction of every keyframe; use occviz find --pred DIR (or --checkpoint) for them")
            index = self.index()
            split = split_scene_names(self.app.ds, q.split)
            sel = select(index, q, split)
        except DataError as e:
            self.status.content = f"**error:** {e}"
            self.matches = []
            self.results.options = (NONE,)
            return []
        here = [k for k in sel.positions if index.scene_names[index.scene[k]] == self.app.scene.name
                and int(index.frame[k]) in self.app.indices]
        elsewhere = sorted({index.scene_names[index.scene[k]] for k in sel.positions} - {self.app.scene.name})
        pos = {int(k): n for n, k in enumerate(sel.positions)}
        self.matches = [(f"frame {int(index.frame[k])}" + "".join(f" · {name} {int(v[pos[int(k)]]):,}" for name, v in sel.figures.items()),
                         int(index.frame[k])) for k in here]
        note = f"{len(self.matches)} in this scene"
        if elsewhere:
            more = len(sel.positions) - len(here)
            note += f"; {more} in {len(elsewhere)} other scene{'s' if len(elsewhere) > 1 else ''} ({', '.join(elsewhere[:4])}" \
                    f"{' ...' if len(elsewhere) > 4 else ''}: occviz scene NAME)"
        self.status.content = f"{len(sel.positions)} of {len(index):,} keyframes match: {note}"
        labels = tuple(label for label, _ in self.matches) or (NONE,)
        self.results.options = labels
        self.results.value = labels[0]
        if self.matches:
            self.jump(labels[0])
        return self.matches

    def jump(self, label: str) -> None:
        """Show the frame of the match ``label`` (the slider moves there)."""
        for name, i in self.matches:
            if name == label:
                self.app.frame_slider.value = i
                self.app._schedule()
                return
