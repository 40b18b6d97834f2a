"""A sink wrapper that adds each keyframe's label audit (``audit/<check>`` voxel layers) before the frame
reaches the sink: ``occviz scene --audit``, ``export --audit``, ``render --audit`` and sessions with an
``audit`` list put it in front of theirs."""

from __future__ import annotations

from occviz.layers.audit import add_audit_layers


class AuditedSink:
    """``AuditedSink(sink, audits)``: ``audits`` maps sample token -> ``occmodel.eval.audit.KeyframeAudit``;
    a frame without one passes unchanged."""

    def __init__(self, sink, audits: dict):
        self.sink, self.audits = sink, audits

    def log_frame(self, layers, rank: int | None = None) -> None:
        add_audit_layers(layers, self.audits)
        self.sink.log_frame(layers, rank)

    def log_summary(self, markdown: str) -> None:
        self.sink.log_summary(markdown)

    def close(self) -> None:
        self.sink.close()
