"""Shared fixtures: scene files and small simulation helpers (real Diagrams, no mocks)."""

from pathlib import Path

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from drake_tacto import DIAGRAMS_DIR
from drake_tacto.scene import Scenario, load_scenario
from drake_tacto.simulate import build_driven_diagram


@pytest.fixture
def diagrams_dir() -> Path:
    return DIAGRAMS_DIR


def scenario(name: str, *, noise_free: bool = False, **changes: object) -> Scenario:
    """A freshly loaded scene file (never shared between tests)."""
    s = load_scenario(DIAGRAMS_DIR / f"{name}.yaml")
    s.tactile.noise_free = noise_free
    for key, value in changes.items():
        setattr(s, key, value)
    return s


def run(s: Scenario, duration_s: float, *, seed: int = 0, log: bool = True):
    """Simulate a driven scene; returns (diagram, scene, simulator)."""
    diagram, scene = build_driven_diagram(s, seed=seed, log_samples=log)
    simulator = Simulator(diagram)
    simulator.Initialize()
    simulator.AdvanceTo(duration_s)
    return diagram, scene, simulator


def window(samples: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """Rows of a sample array whose timestamp (column 0) lies in [t0, t1]."""
    return samples[(samples[:, 0] >= t0) & (samples[:, 0] <= t1)]
