"""Plots: one or several profiles with labels; figures returned and PNGs written."""

from __future__ import annotations

import matplotlib.pyplot as plt
import pytest

from dlirl.culture.plots import plot_densities, plot_styles, plot_ttc, write_plots
from dlirl.culture.profile import profile


def test_plots_overlay_several_profiles(tmp_path, highway) -> None:
    a = profile(highway, label="logs")
    b = profile(highway, rate_hz=5.0, label="5 Hz")
    fig = plot_densities([a, b.to_json()], ["logs", "rollouts"], path=tmp_path / "d.png")
    assert len(fig.axes) == 8  # 4 panels, each with a difference axis
    assert [ln.get_label() for ln in fig.axes[0].lines] == ["logs", "rollouts"]
    assert (tmp_path / "d.png").read_bytes()[:4] == b"\x89PNG"
    fig_s = plot_styles(a)
    assert len(fig_s.axes[0].collections) == 3  # one scatter per style
    fig_t = plot_ttc([a, b])
    assert len(fig_t.axes) == 9 and len(fig_t.axes[0].lines) == 2
    for f in (fig, fig_s, fig_t):
        plt.close(f)
    paths = write_plots([a, b], tmp_path / "all")
    assert [p.name for p in paths] == ["densities.png", "styles.png", "ttc.png"]
    with pytest.raises(ValueError, match="2 profiles but 1 labels"):
        plot_ttc([a, b], ["x"])
