"""The design's figures as plain arrays (FRFs, fit, stability condition) for recorders."""

from __future__ import annotations

from typing import Any

from rc.design import RCDesign
from rc.qfilter import QFilter
from rc.stability import condition_values


def design_plot_data(design: RCDesign, name: str = "design") -> dict[str, Any]:
    """FRFs T_i, the fit T_fit on the first FRF's grid, and |1 - T_i L| (Q = 1) and
    |Q (1 - T_i L)| per FRF, in the form :func:`hil.recording.design_plots_json` takes."""
    learning, q = design.learning_filter, design.q_filter
    identity = QFilter.identity(design.ts)
    freq = design.frfs[0].freq_hz
    return {
        "name": name,
        "q_cutoff_hz": design.cutoff_hz,
        "margin": design.margin_target,
        "frfs": [
            {"name": f.label, "freq_hz": f.freq_hz, "response": f.response, "variance": f.variance}
            for f in design.frfs
        ],
        "fit": {"freq_hz": freq, "response": design.model.response(freq)},
        "stability": [
            {
                "name": f.label,
                "freq_hz": f.freq_hz,
                "without_q": condition_values(f, learning, identity),
                "with_q": condition_values(f, learning, q),
            }
            for f in design.frfs
        ],
    }
