"""Drawing our figures leaves the importer's matplotlib alone.

A notebook that imports grip_lightning to draw a comparison must keep its own backend, so
the figure code uses the ``Figure`` object API: no ``matplotlib.use``, no pyplot. Checked in
a fresh interpreter, since other tests in this process may have imported pyplot already.
Only the sweep report imports pyplot (optuna draws with it), and still keeps the backend.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import sys
    from pathlib import Path
    from types import SimpleNamespace

    import matplotlib
    import torch

    out = Path(sys.argv[1])
    BACKEND = "module://notebook_like"
    from grip_lightning.eval import figures
    from grip_lightning.experiments import ablation, compare, sweep  # noqa: F401

    # two scenes, three agents, 3 history + 2 future steps
    g = torch.Generator().manual_seed(0)
    batch = SimpleNamespace(
        pos=torch.randn(2, 3, 5, 2, generator=g), valid=torch.ones(2, 3, 5, dtype=torch.bool),
        agent_mask=torch.ones(2, 3, dtype=torch.bool), scored=torch.ones(2, 3, dtype=torch.bool),
        agent_type=torch.tensor([[1, 3, 4], [2, 1, 5]]), scene_id=torch.tensor([7, 8]),
        history=3)
    figs = {
        "scenes": figures.scenes_figure(batch, torch.randn(2, 3, 2, 2, generator=g), n=2),
        "errors": figures.errors_figure({"cv": {"vehicle": [0.5, 1.0]}}),
        "curves": compare.curves_figure([compare.RunSummary(
            "a", Path("a"), val_curve=[(0, 2.0), (1, 1.8)], train_curve=[(0, 3.0)])]),
    }
    rows = ablation.discover(sys.argv[2])[:2]
    figs["ablation"] = ablation.chart(rows, {rows[0].key: [{"test/wsade": 3.0}]}, "short")
    for name, fig in figs.items():
        fig.savefig(out / f"{name}.png")
    assert "matplotlib.pyplot" not in sys.modules, "a figure went through pyplot"
    assert matplotlib.get_backend() == BACKEND, matplotlib.get_backend()

    # optuna's plots need pyplot; the backend still stays the caller's
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study()
    study.optimize(lambda t: t.suggest_float("x", 0, 1) ** 2, n_trials=3)
    assert any(w.startswith("wrote") for w in sweep._plots(study, out / "sweep"))
    assert matplotlib.get_backend() == BACKEND, matplotlib.get_backend()
    print("ok", sorted(figs))
""")


def test_figures_keep_the_backend_and_skip_pyplot(tmp_path) -> None:
    configs = os.path.join(os.path.dirname(__file__), "..", "..", "configs", "ablation")
    # an Agg-based backend under its own name, like a notebook's inline one (optuna's plots
    # need an Agg canvas), so a switch to "agg" would show
    (tmp_path / "notebook_like.py").write_text(
        "from matplotlib.backends.backend_agg import FigureCanvas, FigureManager  # noqa\n")
    path = os.pathsep.join(p for p in (str(tmp_path), os.environ.get("PYTHONPATH")) if p)
    env = {**os.environ, "MPLBACKEND": "module://notebook_like", "PYTHONPATH": path}
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), configs], env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip() == "ok ['ablation', 'curves', 'errors', 'scenes']"
    for name in ("ablation", "curves", "errors", "scenes"):
        assert (tmp_path / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
