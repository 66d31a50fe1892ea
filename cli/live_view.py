"""The live view in a terminal (``ccert campaign watch``): one line per stream."""

from __future__ import annotations

from datetime import UTC, datetime

from ccert.schemas.lab_stream import LiveStreamView, LiveView

__all__ = ["stream_line", "stream_lines"]


def stream_line(s: LiveStreamView, alpha: float) -> str:
    """``stream controller: samples/planned (periods) b⁻ … b⁺ vs α, rule[: reason]``."""
    head = f"{s.stream_id} {s.controller}: {s.samples}/{s.planned} samples ({s.periods} periods)"
    if s.bounds:
        b = s.bounds[-1]
        head += f", b ∈ [{b.b_lower:.4g}, {b.b_upper:.4g}] ({b.kind}, {b.periods} periods)"
        head += f" vs α = {alpha:g}"
    if s.frequency:
        peak = max(s.frequency, key=lambda f: f.gain)
        head += f", max ‖T̂e‖ {peak.gain:.4g} ± {2 * peak.sigma:.2g} at {peak.omega:.3g} rad/s"
    rule = s.stop.rule if s.stop is not None else s.rule
    head += f"; {rule}"
    if s.stop is not None:
        head += f": {s.stop.reason}"
    if s.state == "finished":
        head += f"; finished, test {s.test_id}" if s.test_id else "; finished, no record"
    return head


def stream_lines(view: LiveView) -> list[str]:
    """The view's lines, stamped with the time they are printed."""
    now = datetime.now(UTC).strftime("%H:%M:%S")
    if not view.streams:
        return [f"{now} campaign {view.campaign_id}: no live tests yet"]
    return [f"{now} {stream_line(s, view.alpha)}" for s in view.streams]
