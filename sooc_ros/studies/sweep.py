"""The sweep study of `sooc sweep`: the sweep service's points (sweep.run), then its figures
through analysis/ (analysis.sweep_figures)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

from ..analysis.sweep_figures import draw_figures
from ..sweep import Sweep, run, table

__all__ = ["run_sweep"]


def run_sweep(sweep: Sweep, out: Path, backend: str = "local", workers: int = 2,
              address: Optional[str] = None, resume: bool = False, progress: bool = True,
              figures: bool = True) -> dict:
    """sweep.run, then (figures) the sweep's figures from its results; the summary lists them."""
    summary = run(sweep, out, backend=backend, workers=workers, address=address, resume=resume,
                  progress=progress)
    figs = draw_figures(table(out), sweep, out) if figures else []
    return {**summary, "figures": [str(f) for f in figs]}
