"""Render-rate rows of the simulated studio for ``lumocap bench spine``."""
from __future__ import annotations


def run(quick: bool) -> list[dict]:
    """Rows ``bench="spine"``, ``case="render 640x480"``: ms per frame and frames/s per camera."""
    from .render import render_rate

    return render_rate(quick)
