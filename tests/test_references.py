"""Tests of controller_service.references: exact derivatives, flatness, feasibility, input errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from controller_service.robot import ReferenceSample, RobotGeometry, flat_state
from controller_service.references import (
    REFERENCE_KINDS,
    Circle,
    FigureEight,
    Reference,
    TrajectoryError,
    Sinusoid,
    Waypoints,
    make_reference,
)

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
S_CURVE_CSV = SCENARIOS / "waypoints_s_curve.csv"
GEOMETRY = RobotGeometry()  # l = 0.5, phi_max = 1.45 (spec §9)


def s_curve_points(spacing: float = 0.5, duration: float = 12.0) -> np.ndarray:
    """A smooth S-curve (lane change with level ends) sampled every ``spacing`` s."""
    t = np.arange(0.0, duration + spacing / 2, spacing)
    y = 3.0 * (t / duration - np.sin(2.0 * np.pi * t / duration) / (2.0 * np.pi))
    return np.column_stack([t, 1.2 * t, y])


def write_csv(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def csv_text(points: np.ndarray, header: str = "t,x,y") -> str:
    return header + "\n" + "".join(f"{float(t)!r},{float(x)!r},{float(y)!r}\n" for t, x, y in points)


REFERENCES = {
    "sinusoid": lambda: Sinusoid(),
    "circle": lambda: Circle(radius=1.5, omega=0.7, cx=0.3, cy=-0.2, phase=0.4),
    "figure_eight": lambda: FigureEight(a=2.0, omega=0.3, cx=0.5, cy=1.0),
    "waypoints": lambda: Waypoints(s_curve_points(), source="s-curve"),
}


@pytest.fixture(params=sorted(REFERENCES))
def reference(request: pytest.FixtureRequest) -> Reference:
    return REFERENCES[request.param]()


def test_kinds_registry() -> None:
    assert set(REFERENCE_KINDS) == {"sinusoid", "circle", "figure_eight", "waypoints"}
    for kind, cls in REFERENCE_KINDS.items():
        assert cls.kind == kind


def test_derivatives_match_central_differences(reference: Reference) -> None:
    # Times off the waypoint grid (multiples of 0.5 s), so no difference straddles a knot.
    h = 1e-5
    for t in np.linspace(0.137, 11.7, 23):
        t = float(t)
        centre = reference.sample(t)
        ahead, behind = reference.sample(t + h), reference.sample(t - h)
        assert isinstance(centre, ReferenceSample)
        for base in (0, 4):  # x block, y block
            for order in range(3):
                difference = (ahead[base + order] - behind[base + order]) / (2.0 * h)
                exact = centre[base + order + 1]
                assert difference == pytest.approx(exact, rel=1e-7, abs=1e-7), (t, base, order)


def test_open_loop_flatness(reference: Reference) -> None:
    """Spec §2: v_d from flat_state drives the kinematics from q_d(0) along (x_d, y_d)."""
    l = GEOMETRY.l

    def kinematics(t: float, q: np.ndarray) -> list[float]:
        desired = flat_state(reference.sample(t), l)
        theta, phi = q[2], q[3]
        return [math.cos(theta) * desired.v1, math.sin(theta) * desired.v1,
                math.tan(phi) / l * desired.v1, desired.v2]

    start = flat_state(reference.sample(0.0), l)
    grid = np.linspace(0.0, 10.0, 1001)
    solution = solve_ivp(kinematics, (0.0, 10.0), [start.x, start.y, start.theta, start.phi],
                         method="DOP853", rtol=1e-12, atol=1e-12, max_step=0.02, t_eval=grid)
    assert solution.success, solution.message
    desired = [flat_state(reference.sample(float(t)), l) for t in grid]
    x_error = np.abs(solution.y[0] - [d.x for d in desired])
    y_error = np.abs(solution.y[1] - [d.y for d in desired])
    assert max(x_error.max(), y_error.max()) <= 1e-8


def test_paper_sinusoid_peak_steering() -> None:
    """Spec §2: |phi_d| peaks at atan(l π²) at t = k + 1/2 (78.5° for l = 0.5)."""
    reference = Sinusoid()
    l = GEOMETRY.l
    peak = math.atan(l * math.pi ** 2)
    assert math.degrees(peak) == pytest.approx(78.5, abs=0.05)
    for k in range(10):
        assert abs(flat_state(reference.sample(k + 0.5), l).phi) == pytest.approx(peak, rel=1e-12)
    grid = np.arange(0, 10001) * 1e-3
    phis = np.array([abs(flat_state(reference.sample(float(t)), l).phi) for t in grid])
    assert phis.max() <= peak + 1e-12
    peaks = grid[phis > peak - 1e-9]
    assert np.allclose((peaks - 0.5) % 1.0, 0.0, atol=1e-9)
    reference.check_feasible(20.0, GEOMETRY)  # 1.37 < 1.45


def test_figure_eight_speed_never_zero() -> None:
    a, omega = 2.0, 0.3
    reference = FigureEight(a=a, omega=omega)
    period = 2.0 * math.pi / omega
    speeds = [math.hypot(s.dx, s.dy) for s in map(reference.sample, np.linspace(0.0, period, 20001))]
    bound = a * omega * math.sqrt(7.0) / 4.0
    assert min(speeds) >= bound * (1.0 - 1e-12)
    assert min(speeds) == pytest.approx(bound, rel=1e-6)
    first = reference.sample(0.0)
    assert (first.x, first.y) == (0.0, 0.0)
    reference.check_feasible(period, GEOMETRY)


def test_circle_counter_clockwise_constant_steering() -> None:
    reference = Circle(radius=2.0, omega=0.5)
    l = GEOMETRY.l
    for t in np.linspace(0.0, 12.0, 25):
        ref = reference.sample(float(t))
        assert math.hypot(ref.x, ref.y) == pytest.approx(2.0)
        assert ref.x * ref.dy - ref.y * ref.dx > 0.0  # angular momentum about the centre: CCW
        desired = flat_state(ref, l)
        assert desired.phi == pytest.approx(math.atan(l / 2.0), rel=1e-12)
        assert desired.v1 == pytest.approx(1.0)
        assert desired.v2 == pytest.approx(0.0, abs=1e-12)
    clockwise = flat_state(Circle(radius=2.0, omega=-0.5).sample(1.0), l)
    assert clockwise.phi == pytest.approx(-math.atan(l / 2.0), rel=1e-12)


def test_waypoints_interpolate_and_match_spline() -> None:
    points = s_curve_points()
    reference = Waypoints(points)
    for t, x, y in points:
        ref = reference.sample(float(t))
        assert (ref.x, ref.y) == (pytest.approx(x, abs=1e-12), pytest.approx(y, abs=1e-12))
    grid = np.linspace(0.0, 12.0, 997)
    for coordinate, offset in (("x", 0), ("y", 4)):
        spline = reference.spline(coordinate)
        for order in range(4):
            scalar = np.array([reference.sample(float(t))[offset + order] for t in grid])
            assert np.allclose(scalar, spline(grid, nu=order), rtol=0.0, atol=1e-11)
    # The interpolant reproduces the smooth curve it was sampled from.
    ref = reference.sample(6.25)
    assert ref.dx == pytest.approx(1.2, abs=1e-3)
    assert ref.y == pytest.approx(3.0 * (6.25 / 12.0 - math.sin(2.0 * math.pi * 6.25 / 12.0) / (2.0 * math.pi)),
                                  abs=1e-4)


def test_waypoints_time_range() -> None:
    reference = Waypoints(s_curve_points(), source="s-curve")
    reference.check_feasible(12.0, GEOMETRY)
    with pytest.raises(TrajectoryError, match=r"duration 13 s exceeds the last waypoint time t = 12 s"):
        reference.check_feasible(13.0, GEOMETRY)
    with pytest.raises(TrajectoryError, match="outside the waypoint time range"):
        reference.sample(12.5)
    late_start = s_curve_points()
    late_start[:, 0] += 1.0
    with pytest.raises(TrajectoryError, match="after the simulation start"):
        Waypoints(late_start).check_feasible(5.0, GEOMETRY)


def test_shipped_s_curve_is_feasible() -> None:
    reference = Waypoints.from_csv(S_CURVE_CSV)
    assert len(reference.points) >= 20
    assert (reference.t_start, reference.t_end) == (0.0, 20.0)
    assert np.all(np.diff(reference.points[:, 1]) > 0.0)  # forward along x
    reference.check_feasible(20.0, RobotGeometry(l=0.5, phi_max=1.45))


def test_waypoints_csv_roundtrip(tmp_path: Path) -> None:
    points = s_curve_points()
    text = "# comment line\n\n" + csv_text(points)
    reference = Waypoints.from_csv(write_csv(tmp_path / "ok.csv", text))
    assert np.array_equal(reference.points, points)


def test_waypoints_unsorted_names_the_line(tmp_path: Path) -> None:
    points = s_curve_points()
    points[[3, 4]] = points[[4, 3]]  # data row 4 now goes back in time; it is file line 6 (header: line 1)
    path = write_csv(tmp_path / "unsorted.csv", csv_text(points))
    with pytest.raises(TrajectoryError, match=r"unsorted\.csv, line 6: t = 1\.5 s is not greater than .*strictly"):
        Waypoints.from_csv(path)
    with pytest.raises(TrajectoryError, match=r"row 4: t = 1\.5 s is not greater"):
        Waypoints(points)


def test_waypoints_too_short(tmp_path: Path) -> None:
    path = write_csv(tmp_path / "short.csv", csv_text(s_curve_points()[:5]))
    with pytest.raises(TrajectoryError, match=r"short\.csv: 5 waypoints, need at least 6"):
        Waypoints.from_csv(path)


def test_waypoints_nan_cell(tmp_path: Path) -> None:
    lines = csv_text(s_curve_points()).splitlines()
    lines[3] = "1.0,nan,0.5"
    path = write_csv(tmp_path / "nan.csv", "\n".join(lines) + "\n")
    with pytest.raises(TrajectoryError, match=r"nan\.csv, line 4, column x: 'nan' is not finite"):
        Waypoints.from_csv(path)
    points = s_curve_points()
    points[2, 2] = np.nan
    with pytest.raises(TrajectoryError, match=r"row 2: non-finite"):
        Waypoints(points)


def test_waypoints_non_numeric_cell(tmp_path: Path) -> None:
    lines = csv_text(s_curve_points()).splitlines()
    lines[6] = "2.5,abc,0.5"
    path = write_csv(tmp_path / "text.csv", "\n".join(lines) + "\n")
    with pytest.raises(TrajectoryError, match=r"text\.csv, line 7, column x: 'abc' is not a number"):
        Waypoints.from_csv(path)


def test_waypoints_wrong_cell_count(tmp_path: Path) -> None:
    lines = csv_text(s_curve_points()).splitlines()
    lines[2] = "0.5,0.6"
    path = write_csv(tmp_path / "cells.csv", "\n".join(lines) + "\n")
    with pytest.raises(TrajectoryError, match=r"cells\.csv, line 3: expected 3 cells t,x,y, got 2"):
        Waypoints.from_csv(path)


def test_waypoints_reversal_is_refused(tmp_path: Path) -> None:
    # Out along the x axis and back along the same line: a cusp at the turn-around.
    x = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 4.0, 3.0, 2.0, 1.0]
    points = np.column_stack([np.arange(10.0), x, np.zeros(10)])
    path = write_csv(tmp_path / "back.csv", csv_text(points))
    with pytest.raises(TrajectoryError, match=r"back\.csv, between lines 7 and 8: the interpolated path reverses near t = 5\.0"):
        Waypoints.from_csv(path)
    # Same, but along a diagonal line, from an array.
    diagonal = np.column_stack([np.arange(10.0), x, 0.5 * np.array(x)])
    with pytest.raises(TrajectoryError, match=r"between rows 5 and 6: .*reverses"):
        Waypoints(diagonal)


def test_waypoints_standing_still_is_refused() -> None:
    points = np.column_stack([np.arange(8.0), np.full(8, 2.0), np.full(8, 1.0)])
    with pytest.raises(TrajectoryError, match="do not move"):
        Waypoints(points)


def test_waypoints_missing_file(tmp_path: Path) -> None:
    with pytest.raises(TrajectoryError, match=r"reference\.file: waypoint file .*nowhere\.csv does not exist"):
        Waypoints.from_csv(tmp_path / "nowhere.csv")


def test_waypoints_bad_header(tmp_path: Path) -> None:
    points = s_curve_points()
    no_header = write_csv(tmp_path / "noheader.csv", csv_text(points).split("\n", 1)[1])
    with pytest.raises(TrajectoryError, match=r"noheader\.csv, line 1: header is .*expected 't,x,y' \(the header row "
                                             r"is required\)"):
        Waypoints.from_csv(no_header)
    wrong = write_csv(tmp_path / "wrong.csv", csv_text(points, header="time,x,y"))
    with pytest.raises(TrajectoryError, match=r"header is 'time,x,y', expected 't,x,y'"):
        Waypoints.from_csv(wrong)
    empty = write_csv(tmp_path / "empty.csv", "")
    with pytest.raises(TrajectoryError, match="empty"):
        Waypoints.from_csv(empty)


def test_waypoints_array_shape() -> None:
    with pytest.raises(TrajectoryError, match=r"\(N, 3\) table"):
        Waypoints(np.zeros((8, 2)))


def test_check_feasible_refuses_excess_steering() -> None:
    # amplitude 2: |phi_d| peaks at atan(0.5 · 2 π²) = 1.470 rad at t = 0.5 s.
    reference = Sinusoid(amplitude=2.0)
    with pytest.raises(TrajectoryError, match=r"reference: steering phi_d = -1\.450\d* rad at t = 0\.4\d\d s exceeds "
                                             r"robot\.phi_max = 1\.45 \(peak \|phi_d\| = 1\.470 rad at t = 0\.500 s\)"):
        reference.check_feasible(10.0, GEOMETRY)
    reference.check_feasible(10.0, RobotGeometry(phi_max=1.5))


def test_check_feasible_refuses_a_stop() -> None:
    with pytest.raises(TrajectoryError, match=r"speed .* at t = 0\.500 s is \(near\) zero"):
        Sinusoid(speed=0.0).check_feasible(2.0, GEOMETRY)
    with pytest.raises(TrajectoryError, match=r"speed .* at t = 0\.000 s is \(near\) zero"):
        Circle(omega=0.0).check_feasible(2.0, GEOMETRY)


def test_a_feasible_analytic_reference_is_checked_once_and_a_refused_one_every_time(monkeypatch) -> None:
    sampled = []   # the grid times sampled, however they are drawn
    sample, sample_array = Sinusoid.sample, Sinusoid._sample_array
    monkeypatch.setattr(Sinusoid, "sample", lambda self, t: sampled.append(t) or sample(self, t))
    monkeypatch.setattr(Sinusoid, "_sample_array",
                        lambda self, k0, n, h: sampled.extend(range(k0, k0 + n)) or sample_array(self, k0, n, h))
    Sinusoid(amplitude=0.618034).check_feasible(3.0, GEOMETRY)
    assert len(sampled) == 3001
    Sinusoid(amplitude=0.618034).check_feasible(3.0, GEOMETRY)   # the same reference, duration, step, robot
    assert len(sampled) == 3001
    Sinusoid(amplitude=0.618034).check_feasible(3.0, RobotGeometry(l=0.6))   # another robot: checked
    Sinusoid(amplitude=0.618034).check_feasible(4.0, GEOMETRY)                # a longer run: checked
    assert len(sampled) == 3001 + 3001 + 4001
    for _ in range(2):   # refused each time, never remembered
        with pytest.raises(TrajectoryError, match=r"exceeds robot\.phi_max"):
            Sinusoid(amplitude=2.0).check_feasible(1.0, GEOMETRY)


def test_check_feasible_grid_includes_duration() -> None:
    # A duration off the step grid is still checked up to its end and does not fail.
    Circle().check_feasible(1.2345, GEOMETRY, step=0.01)
    with pytest.raises(TrajectoryError, match="step"):
        Circle().check_feasible(1.0, GEOMETRY, step=0.0)


def _outcome(reference: Reference, duration: float, geometry: RobotGeometry, step: float) -> str:
    try:
        reference.check_feasible(duration, geometry, step=step)
    except TrajectoryError as exc:
        return str(exc)
    return "feasible"


@pytest.mark.parametrize("chunk", [7, 1000])
def test_check_feasible_drawn_in_chunks_says_what_one_draw_of_the_grid_says(monkeypatch, chunk) -> None:
    """Chunk edges and the off-grid end inside a chunk, the first failure in a later chunk."""
    import controller_service.references as references

    cases = [(Sinusoid(amplitude=2.0), 10.0, GEOMETRY, 1e-3),          # steering at sample 482
             (Sinusoid(amplitude=2.0), 1.0, GEOMETRY, 1e-4),           # the same at sample 4,820
             (Sinusoid(amplitude=2.0), 10.0, RobotGeometry(phi_max=1.5), 1e-3),
             (Sinusoid(speed=0.0), 2.0, GEOMETRY, 1e-3),
             (Circle(), 1.2345, GEOMETRY, 0.01),                       # off the grid: 124 + the end
             (Circle(omega=0.0), 0.0695, GEOMETRY, 0.01),
             (FigureEight(a=2.0, omega=0.3), 9.99, RobotGeometry(l=3.0), 0.003),
             (Waypoints(s_curve_points(), source="s-curve"), 12.0, GEOMETRY, 0.007),
             (Waypoints(s_curve_points(), source="s-curve"), 13.0, GEOMETRY, 0.01)]
    references._FEASIBLE.clear()
    whole = [_outcome(*case) for case in cases]
    monkeypatch.setattr(references, "_CHECK_CHUNK", chunk)
    references._FEASIBLE.clear()
    assert [_outcome(*case) for case in cases] == whole
    assert whole.count("feasible") not in (0, len(whole))


def test_make_reference_builds_each_kind(tmp_path: Path) -> None:
    assert isinstance(make_reference("sinusoid", {}), Sinusoid)
    circle = make_reference("circle", {"radius": 3, "omega": -0.2})
    assert (circle.radius, circle.omega) == (3.0, -0.2)
    eight = make_reference("figure_eight", {"a": 1.5})
    assert eight.parameters() == {"a": 1.5, "omega": 0.3, "cx": 0.0, "cy": 0.0}
    write_csv(tmp_path / "path.csv", csv_text(s_curve_points()))
    waypoints = make_reference("waypoints", {"file": "path.csv"}, base_dir=tmp_path)
    assert isinstance(waypoints, Waypoints)
    assert make_reference("sinusoid", {"kind": "sinusoid", "amplitude": 0.5}).amplitude == 0.5


def test_make_reference_errors_name_the_parameter(tmp_path: Path) -> None:
    with pytest.raises(TrajectoryError, match=r"reference\.radiuss: unknown parameter .*allowed: radius, omega, cx, "
                                             r"cy, phase"):
        make_reference("circle", {"radiuss": 2.0})
    with pytest.raises(TrajectoryError, match=r"reference\.omega: got 'fast', expected a number"):
        make_reference("sinusoid", {"omega": "fast"})
    with pytest.raises(TrajectoryError, match=r"reference\.speed: got True, expected a number"):
        make_reference("sinusoid", {"speed": True})
    with pytest.raises(TrajectoryError, match=r"reference\.a: got inf, expected a finite number"):
        make_reference("figure_eight", {"a": math.inf})
    with pytest.raises(TrajectoryError, match=r"reference\.radius: got -1.0, expected > 0"):
        make_reference("circle", {"radius": -1.0})
    with pytest.raises(TrajectoryError, match=r"reference\.kind: got 'spiral', expected one of circle, figure_eight"):
        make_reference("spiral", {})
    with pytest.raises(TrajectoryError, match=r"reference\.file: missing"):
        make_reference("waypoints", {})
    with pytest.raises(TrajectoryError, match=r"reference\.amplitude: unknown parameter .*allowed: file"):
        make_reference("waypoints", {"file": "x.csv", "amplitude": 1.0})
    with pytest.raises(TrajectoryError, match=r"reference\.file: got 3, expected a path"):
        make_reference("waypoints", {"file": 3})
    with pytest.raises(TrajectoryError, match=r"reference\.file: waypoint file .*absent\.csv does not exist"):
        make_reference("waypoints", {"file": "absent.csv"}, base_dir=tmp_path)


def test_reference_error_is_a_value_error() -> None:
    assert issubclass(TrajectoryError, ValueError)


@pytest.mark.parametrize("k0,n,h", [(0, 1000, 1e-3), (7321, 257, 1e-3), (0, 500, 2e-3), (3, 1, 1e-3)])
def test_sample_steps_is_sample_at_each_step_bit_for_bit(reference: Reference, k0: int, n: int, h: float) -> None:
    """The lockstep loop draws a block at once (array math for the analytic kinds): the same bits."""
    if k0 * h > 10.0 and isinstance(reference, Waypoints):
        k0 = 0
    drawn = reference.sample_steps(k0, n, h)
    one_by_one = [reference.sample(k * h) for k in range(k0, k0 + n)]
    assert len(drawn) == n and all(type(sample) is ReferenceSample for sample in drawn)
    # integer views: equal bits, so -0.0 against 0.0 would fail too
    assert np.array_equal(np.array(drawn).view(np.int64), np.array(one_by_one).view(np.int64))


def test_every_kind_is_sampled_by_the_c_library() -> None:
    from controller_service import native

    assert set(REFERENCE_KINDS) == set(native.KINDS)
