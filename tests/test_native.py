"""The control math in C (controller_service/native) equals the Python it replaced, run for run.

tests/_control_python.py is the project's Python robot formulas, reference samples and law
steps as they were before they moved to C. Each of the paper's six runs and each shipped
scenario runs twice in process against the same plant FMU: once as the product runs it (the C
laws and references), once with the oracle's; every recorded column of every step must agree
to 1e-12 relative (they agree bit for bit today), and the reproduction's Table I and claims,
computed from both, must read the same.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import _control_python as oracle
from controller_service import native
from controller_service.laws import LAWS, make_law
from controller_service.references import Waypoints
from controller_service.robot import ReferenceSample, RobotGeometry
from orchestration import reproduce
from orchestration.links import InprocLink
from orchestration.run import run_scenario
from orchestration.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ("figure_eight_noise.toml", "circle_disturbance_step.toml", "waypoints_s_curve.toml",
           "unmodeled_dynamics.toml")


class OracleReference:
    """A scenario's reference sampled by the oracle's Python (same parameters)."""

    def __init__(self, reference) -> None:
        if isinstance(reference, Waypoints):
            self._python = oracle.Waypoints(reference)
        else:
            self._python = {"sinusoid": oracle.Sinusoid, "circle": oracle.Circle,
                            "figure_eight": oracle.FigureEight}[reference.kind](**reference.parameters())

    def sample(self, t: float) -> ReferenceSample:
        return self._python.sample(t)

    def sample_steps(self, k0: int, n: int, h: float) -> list[ReferenceSample]:
        return [self._python.sample(k * h) for k in range(k0, k0 + n)]


class OracleLink(InprocLink):
    """The in-process link with the oracle's law of the same kind."""

    def open(self, *, kind, gains, geometry, h, timing="lockstep") -> None:
        super().open(kind=kind, gains=gains, geometry=geometry, h=h, timing=timing)
        self.law = oracle.ORACLE_LAWS[kind](gains, geometry, h)


def _run(scenario, tmp_path: Path, name: str, *, with_oracle: bool, monkeypatch):
    if with_oracle:
        reference = scenario.reference()
        monkeypatch.setattr(type(scenario), "reference", lambda self: OracleReference(reference))
    try:
        return run_scenario(scenario, tmp_path / name, OracleLink() if with_oracle else InprocLink(),
                            keep_series=True)
    finally:
        monkeypatch.undo()


#: Columns that measure the wall clock, not the control math.
CLOCK_COLUMNS = ("rtt_us", "lateness_us", "cmd_age_us", "stale")


def _math(result) -> np.ndarray:
    keep = [i for i, name in enumerate(result.columns) if name not in CLOCK_COLUMNS]
    return result.series[:, keep], [result.columns[i] for i in keep]


def _assert_close(ours: np.ndarray, theirs: np.ndarray, columns) -> None:
    assert ours.shape == theirs.shape
    both_nan = np.isnan(ours) & np.isnan(theirs)
    scale = np.maximum(np.abs(ours), np.abs(theirs))
    bad = ~both_nan & ~(np.abs(ours - theirs) <= 1e-12 * scale)
    if bad.any():
        row, column = np.argwhere(bad)[0]
        raise AssertionError(f"{columns[column]} at step {row}: C {ours[row, column]!r}, Python {theirs[row, column]!r}")


@pytest.fixture(scope="module")
def paper_runs(tmp_path_factory):
    """The six paper runs, C and oracle, with their results."""
    monkeypatch = pytest.MonkeyPatch()
    out = tmp_path_factory.mktemp("paper")
    runs = {}
    for key, scenario in reproduce.paper_scenarios().items():
        ours = _run(scenario, out, f"{key}-c", with_oracle=False, monkeypatch=monkeypatch)
        theirs = _run(scenario, out, f"{key}-py", with_oracle=True, monkeypatch=monkeypatch)
        runs[key] = (ours, theirs)
    return runs


@pytest.mark.parametrize("key", [(kind, case) for case in ("c1", "c2") for kind in ("hc", "ftc", "fc")],
                         ids=lambda key: "-".join(key))
def test_a_paper_run_is_the_pythons_to_1e_12(paper_runs, key):
    ours, theirs = paper_runs[key]
    assert ours.status == theirs.status == "ok"
    (values, columns), (oracle_values, _) = _math(ours), _math(theirs)
    _assert_close(values, oracle_values, columns)
    assert np.array_equal(values, oracle_values, equal_nan=True)   # today: bit for bit


def test_table_i_and_the_claims_read_the_same(paper_runs):
    ours = {key: pair[0] for key, pair in paper_runs.items()}
    theirs = {key: pair[1] for key, pair in paper_runs.items()}
    assert reproduce.table1_rows(ours) == reproduce.table1_rows(theirs)
    gamma = next(iter(ours.values())).scenario.data["metrics"]["gamma"]
    assert reproduce.claims_markdown(ours, gamma) == reproduce.claims_markdown(theirs, gamma)


@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_scenario_is_the_pythons_to_1e_12(tmp_path, monkeypatch, name):
    scenario = load_scenario(ROOT / "scenarios" / name)
    ours = _run(scenario, tmp_path, "c", with_oracle=False, monkeypatch=monkeypatch)
    theirs = _run(scenario, tmp_path, "py", with_oracle=True, monkeypatch=monkeypatch)
    assert ours.status == theirs.status
    (values, columns), (oracle_values, _) = _math(ours), _math(theirs)
    _assert_close(values, oracle_values, columns)


@pytest.mark.parametrize("kind", sorted(LAWS))
def test_each_law_matches_the_python_step_on_random_measurements(kind):
    """Off the closed loop too: noisy, far-off and clamped states, a reset in between."""
    rng = np.random.default_rng(7)
    geometry = RobotGeometry(l=0.6, delta=0.25, phi_max=1.3)
    ours, theirs = make_law(kind, None, geometry, 2e-3), oracle.ORACLE_LAWS[kind](None, geometry, 2e-3)
    reference = oracle.FigureEight(a=1.5, omega=0.4)
    for k in range(3000):
        if k == 1500:
            ours.reset()
            theirs.reset()
        q = tuple(rng.normal((0.0, 0.5, 0.3, 0.0), (1.0, 1.0, 2.0, 1.0)).tolist())
        ref = reference.sample(k * 2e-3)
        assert ours.step(k, q, ref) == theirs.step(k, q, ref)
        assert np.array_equal(ours.diagnostics, theirs.diagnostics, equal_nan=True)


def test_a_law_refuses_a_reference_that_stops_as_the_python_did():
    still = ReferenceSample(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    for kind in ("hc", "fc"):
        with pytest.raises(ValueError, match=r"reference: speed is zero at x=0\.0, y=0\.0; heading is undefined"):
            make_law(kind).step(0, (0.0, 0.0, 0.0, 0.0), still)
        with pytest.raises(ValueError, match="speed is zero"):
            oracle.ORACLE_LAWS[kind]().step(0, (0.0, 0.0, 0.0, 0.0), still)


@pytest.mark.parametrize("kind", sorted(LAWS))
def test_state_and_restore_continue_bit_for_bit(kind):
    law, twin = make_law(kind), make_law(kind)
    reference = oracle.Sinusoid()
    q = (-2.0, -1.0, math.atan(math.pi), 0.0)
    for k in range(50):
        law.step(k, q, reference.sample(k * 1e-3))
    twin.restore(law.state())
    for k in range(50, 80):
        ref = reference.sample(k * 1e-3)
        assert law.step(k, q, ref) == twin.step(k, q, ref)
    with pytest.raises(ValueError, match=f"expected {len(law.state())} bytes of a {kind} state"):
        twin.restore(b"short")


def test_the_library_is_built_for_its_sources_and_flags(tmp_path, monkeypatch):
    """A change to a source or a flag gives another library; the cache is keyed by both."""
    monkeypatch.setenv("WMR_COSIM_CACHE", str(tmp_path))
    key = native.source_hash()
    path = native.library_path()
    assert path == tmp_path / "native" / key / native.LIBRARY_NAME and path.is_file()
    monkeypatch.setattr(native, "CFLAGS", (*native.CFLAGS, "-DWMR_TEST_FLAG"))
    assert native.source_hash() != key


def test_no_compiler_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("CC", "no-such-compiler")
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(native.NativeBuildError, match=r"no C compiler found \(tried \$CC, cc, gcc\)"):
        native.build(tmp_path / "out")
