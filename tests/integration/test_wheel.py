"""Packaging: a wheel built from the tree installs into a fresh virtual environment outside the clone, and the
installed command finds its shipped scenario (package data) and runs the paper's cell there.

The dependencies come from PyPI (pinned by requirements.lock; pip's cache makes it quick after .ci/run's own
install). Slow: minutes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
#: What is not part of the source tree (built, installed or written by a run).
NOT_SOURCE = (".git", ".venv", "out", "build", "dist", "*.egg-info", "__pycache__", ".pytest_cache", ".mypy_cache",
              ".ruff_cache", "*.sqlite3*")
#: The whole paper cell as real processes, on 2 loaded cores.
RUN_WALL_S = 420


def _sh(argv: list[str], *, cwd: Path, timeout_s: float, env: dict[str, str] | None = None) -> str:
    out = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=timeout_s, env=env)
    assert out.returncode == 0, f"{' '.join(argv)} exited {out.returncode}:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out.stdout


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with the wheel installed (outside the clone); its bin directory."""
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(*NOT_SOURCE))
    _sh([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(root / "dist"), str(src)],
        cwd=root, timeout_s=300)
    (wheel,) = (root / "dist").glob("microfab-*.whl")
    venv = root / "venv"
    _sh([sys.executable, "-m", "venv", str(venv)], cwd=root, timeout_s=120)
    _sh([str(venv / "bin" / "pip"), "install", "--quiet", "-c", str(REPO / "requirements.lock"), str(wheel)],
        cwd=root, timeout_s=900)
    shutil.rmtree(src)  # nothing of the tree is left to lean on
    return venv / "bin"


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.setdefault("MUJOCO_GL", "egl")
    return env


@pytest.mark.slow
@pytest.mark.timeout(1560)  # the fixture comes first: wheel <= 300 s, venv <= 120 s, install <= 900 s
def test_the_installed_wheel_checks_its_shipped_scenario(installed: Path, tmp_path: Path) -> None:
    out = _sh([str(installed / "microfab"), "scenario", "check"], cwd=tmp_path, timeout_s=120, env=_env())
    assert "site-packages/scenarios/paper.toml: ok" in out, out
    assert "/work/" not in out and str(REPO) not in out
    version = _sh([str(installed / "microfab"), "--version"], cwd=tmp_path, timeout_s=60, env=_env())
    assert version.strip() == "microfab 0.1.0"
    # the lean core: no ffmpeg (the [video] extra), the view's page shipped
    py = str(installed / "python")
    probe = ("import importlib.util as u, deploy.view as v; print(u.find_spec('imageio_ffmpeg') is None, "
             "'<canvas' in v.page())")
    assert _sh([py, "-c", probe], cwd=tmp_path, timeout_s=60, env=_env()).split() == ["True", "True"]


@pytest.mark.slow
@pytest.mark.timeout(RUN_WALL_S + 1560)
def test_the_installed_wheel_runs_the_paper_cell(installed: Path, tmp_path: Path) -> None:
    t0 = time.monotonic()
    out = subprocess.run([str(installed / "microfab"), "run", "--out", str(tmp_path / "paper"), "--max-wall-s",
                          str(RUN_WALL_S - 60)], cwd=tmp_path, capture_output=True, text=True,
                         timeout=RUN_WALL_S, env=_env())
    assert out.returncode == 0, f"{out.stdout[-2000:]}\n{out.stderr[-4000:]}"
    metrics = json.loads((tmp_path / "paper" / "metrics.json").read_text())
    assert metrics["ok"] and metrics["all_orders_done"], metrics["notes"]
    assert time.monotonic() - t0 < RUN_WALL_S
