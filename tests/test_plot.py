"""Figures are produced, non-empty, in the format of the extension, without pyplot."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest

from clfgmr import StateSpace
from clfgmr.plot import FIGURE_KINDS, figure, save_figure
from problems import toy


@pytest.fixture(scope="module")
def model_and_demos():
    model = toy.planted_model()
    return dataclasses.replace(model, state=StateSpace.of_kind("xy")), toy.planted_demos(model, n_samples=60)


@pytest.mark.parametrize("kind", [k for k in FIGURE_KINDS if k != "heading"])
def test_every_figure_is_written(model_and_demos, kind, tmp_path):
    model, demos = model_and_demos
    path = save_figure(figure(kind, model, demos), tmp_path / f"{kind}.png", dpi=40)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_heading_figure_for_a_3d_model(tmp_path):
    model = toy.random_model(3, 3, 1, seed=1)
    model = dataclasses.replace(model, state=StateSpace.of_kind("xyh"))
    import numpy as np

    from clfgmr import Demonstrations

    starts = np.array([[20.0, 10.0, 0.3], [15.0, -12.0, -0.2]])
    traj = model.rollout(starts, 0.05, 80)
    demos = Demonstrations.from_arrays(list(traj), dt=0.05)
    assert save_figure(figure("heading", model, demos), tmp_path / "h.svg").read_text().lstrip().startswith("<?xml")
    assert save_figure(figure("overview", model, demos), tmp_path / "o.pdf").read_bytes()[:4] == b"%PDF"


def test_bad_requests(model_and_demos, tmp_path):
    model, demos = model_and_demos
    with pytest.raises(ValueError, match="needs demonstrations"):
        figure("sea", model, None)
    with pytest.raises(ValueError, match="unsupported"):
        save_figure(figure("field", model, None), tmp_path / "f.jpg")
    with pytest.raises(ValueError, match="heading"):
        figure("heading", model, demos)


def test_plotting_never_imports_pyplot():
    code = ("import dataclasses; from problems import toy; from clfgmr.plot import figure; import sys;"
            "m = toy.planted_model(); figure('field', m, toy.planted_demos(m, n_samples=30));"
            "sys.exit(1 if 'matplotlib.pyplot' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


def test_single_panel_figures_draw_into_a_given_axes(model_and_demos):
    from matplotlib.figure import Figure

    from clfgmr.plot import control_effort_figure, field_figure, sea_figure

    model, demos = model_and_demos
    page = Figure(figsize=(12, 4))
    axes = page.subplots(1, 3)
    for ax, draw in zip(axes, (field_figure, control_effort_figure, sea_figure)):
        assert draw(model, demos, ax=ax) is page
        assert ax.has_data() and ax.get_legend() is not None
    assert len(page.axes) > 3  # the colour bars joined the same page


def test_polar_planes_never_show_negative_distances(model_and_demos):
    from matplotlib.figure import Figure

    from clfgmr.plot import field_figure

    model, demos = model_and_demos
    polar = dataclasses.replace(model, state=StateSpace.of_kind("polar"))
    ax = Figure().subplots()
    field_figure(polar, demos, ax=ax, reproductions=False)
    assert ax.get_xlim()[0] == 0.0
