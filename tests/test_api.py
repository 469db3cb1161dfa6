"""The Python API (``import wmr_cosim``): scenarios from files and dicts, runs over every link,
lockstep and real time, the time series by column, reproduce and sweep as functions, the CLI's
errors, typed and documented signatures, and the worked example of docs/api.md."""

from __future__ import annotations

import inspect
import math
import re
import tomllib
import typing
from pathlib import Path

import numpy as np
import pytest

import wmr_cosim
from controller_service.realtime import DEFAULT_PRIORITY
from orchestration.recorders.timeseries import COLUMNS, REALTIME_COLUMNS, read_timeseries

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"
SHORT = {"simulation.duration": 0.5}


def test_run_in_process_without_out_gives_the_series_by_column_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = wmr_cosim.run(SCENARIOS / "paper_c2.toml", overrides=SHORT, seed=3)
    assert isinstance(result, wmr_cosim.RunResult)
    assert result.status == "ok" and result.exit_code == 0 and result.out_dir is None
    assert result.metrics["link"] == "inproc" and result.service is None and result.metrics["seed"] == 3
    assert result.columns == COLUMNS and result.series.shape == (500, len(COLUMNS))
    assert np.array_equal(result.time, np.arange(500) * 1e-3)            # t = k·h, not a running sum
    assert result["e_y"].shape == (500,) and np.isfinite(result["e_y"]).all()
    assert "e_y" in result and "nope" not in result
    # the metrics are those of the series: final position error from the last row's errors
    assert result.metrics["final_position_error"] == pytest.approx(math.hypot(result["e_x"][-1], result["e_y"][-1]))
    assert list(tmp_path.iterdir()) == []


def test_run_with_out_writes_the_files_of_the_cli_and_the_same_numbers(tmp_path):
    out = tmp_path / "run"
    result = wmr_cosim.run(SCENARIOS / "paper_c1.toml", overrides=SHORT, out=out)
    assert result.out_dir == out
    for name in ("timeseries.csv", "metrics.json", "scenario.toml", "figures/errors.png", "figures/path.png"):
        assert (out / name).is_file(), name
    ts = read_timeseries(out / "timeseries.csv")
    for column in ("e_x", "e_y", "v1", "v2", "theta"):
        assert np.array_equal(ts[column], result[column]), column


def test_without_the_series_a_column_read_says_why(tmp_path):
    result = wmr_cosim.run(SCENARIOS / "paper_c1.toml", overrides={"simulation.duration": 0.1}, out=tmp_path,
                           keep_series=False, figures=False)
    assert result.status == "ok" and result.series is None and (tmp_path / "timeseries.csv").is_file()
    with pytest.raises(KeyError, match=r"'e_y': the run kept no series \(keep_series=False\)"):
        result["e_y"]


def test_a_scenario_from_a_dict_runs_as_the_same_file(tmp_path):
    raw = tomllib.loads((SCENARIOS / "paper_c2.toml").read_text())
    from_dict = wmr_cosim.scenario_from_dict(raw, overrides={**SHORT, "controller.kind": "fc"})
    from_file = wmr_cosim.load_scenario(SCENARIOS / "paper_c2.toml", {**SHORT, "controller.kind": "fc"})
    assert from_dict.data == from_file.data and from_dict.controller_kind == "fc"
    a = wmr_cosim.run(from_dict)
    b = wmr_cosim.run(raw, overrides={**SHORT, "controller.kind": "fc"})
    for column in COLUMNS:
        if column != "rtt_us":   # the measured round trip is the one column that differs run to run
            assert np.array_equal(a[column], b[column], equal_nan=True), column
    assert a.metrics["iae_paper"] == b.metrics["iae_paper"]


def test_the_zenoh_link_gives_the_in_process_numbers_and_names_its_embedded_service():
    inproc = wmr_cosim.run(SCENARIOS / "paper_c2.toml", overrides=SHORT)
    lines: list[str] = []
    zenoh = wmr_cosim.run(SCENARIOS / "paper_c2.toml", overrides=SHORT, link="zenoh", log=lines.append)
    assert zenoh.status == "ok" and zenoh.metrics["link"] == "zenoh"
    assert zenoh.service["embedded"] is True and zenoh.service["id"].startswith("embedded-")
    assert len(lines) == 1 and lines[0].startswith(f"controller: embedded service {zenoh.service['id']!r}")
    for column in COLUMNS:
        if column != "rtt_us":
            assert np.array_equal(inproc[column], zenoh[column], equal_nan=True), column
    assert (zenoh["rtt_us"] > 0).all()


def test_without_a_link_a_zenoh_option_means_zenoh(tmp_path):
    config = tmp_path / "local.json5"
    config.write_text('{ mode: "client" }')            # no connect endpoints: names no service
    result = wmr_cosim.run(SCENARIOS / "paper_c1.toml", overrides={"simulation.duration": 0.1}, zenoh_config=config)
    assert result.status == "ok" and result.metrics["link"] == "zenoh"
    assert result.service["embedded"] is True and result.service["config_file"] == str(config)
    assert result.service["mode"] == "client"            # the file's mode, not a forced peer


def test_a_user_law_runs_over_the_embedded_service_as_in_process():
    scenario = ROOT / "examples" / "laws" / "lookahead.toml"
    short = {"simulation.duration": 0.3}
    inproc = wmr_cosim.run(scenario, overrides=short)
    zenoh = wmr_cosim.run(scenario, overrides=short, link="zenoh")   # its service is allowed this law alone
    assert inproc.status == zenoh.status == "ok" and zenoh.service["embedded"] is True
    assert np.array_equal(inproc["v1"], zenoh["v1"]) and np.array_equal(inproc["e_y"], zenoh["e_y"])


@pytest.mark.serial
def test_the_embedded_service_gets_the_runs_real_time_settings_and_user_law(embedded_started):
    started = embedded_started
    result = wmr_cosim.run(SCENARIOS / "paper_c1.toml", link="zenoh", mode="realtime",
                           overrides={"simulation.duration": 0.2, "realtime.watchdog": 0.5, "realtime.cpu": [0]})
    # as shipped, real time asks for SCHED_FIFO at the default priority; the service is told the same
    assert result.status == "ok"
    assert started[-1].extra_args == ("--rt-priority", str(DEFAULT_PRIORITY), "--cpu", "0")
    assert result.metrics["service"]["low_latency"] is False   # real time: the ordinary transport
    wmr_cosim.run(ROOT / "examples" / "laws" / "lookahead.toml", link="zenoh", overrides={"simulation.duration": 0.1})
    kind = wmr_cosim.load_scenario(ROOT / "examples" / "laws" / "lookahead.toml").controller_kind
    assert started[-1].extra_args[:3] == ("--zenoh-low-latency", "--allow-law", kind)   # lockstep


@pytest.mark.parametrize("options, expected", [
    ({}, True),                      # lockstep on a private loopback pair: the low-latency transport
    ({"low_latency": False}, False),
    ({"low_latency": True}, True),
    ({"zenoh_config": "file"}, False),   # the user's settings (TLS, QoS) are left as they are
])
def test_a_lockstep_embedded_service_is_on_the_low_latency_transport_unless_told_or_configured(
        embedded_started, tmp_path, options, expected):
    if options.get("zenoh_config") == "file":
        config = tmp_path / "local.json5"
        config.write_text('{ mode: "peer" }')
        options = {"zenoh_config": config}
    result = wmr_cosim.run(SCENARIOS / "paper_c1.toml", link="zenoh", overrides={"simulation.duration": 0.05},
                           **options)
    assert result.status == "ok" and result.metrics["service"]["low_latency"] is expected
    assert ("--zenoh-low-latency" in embedded_started[-1].extra_args) is expected


@pytest.mark.serial
def test_a_realtime_run_has_its_timing_columns():
    result = wmr_cosim.run(SCENARIOS / "paper_c1.toml", mode="realtime",
                           overrides={"simulation.duration": 0.3, "realtime.watchdog": 0.5})
    assert result.status == "ok" and result.metrics["mode"] == "realtime"
    assert result.columns == COLUMNS + REALTIME_COLUMNS and len(result.time) == 300
    assert (result["cmd_age_us"] >= 0).all() and set(np.unique(result["stale"])) <= {0.0, 1.0}


@pytest.mark.parametrize("kwargs, error, match", [
    ({"overrides": {"simulation.step": -1.0}}, wmr_cosim.ScenarioError,
     r"paper_c1\.toml: simulation\.step: got -1\.0, expected"),
    ({"overrides": {"controller.kind": "pid"}}, wmr_cosim.ScenarioError, r"controller\.kind: got 'pid'"),
    ({"seed": -2}, wmr_cosim.ScenarioError, r"simulation\.seed: got -2"),
    ({"link": "udp"}, wmr_cosim.ControllerOptionError, r"^--link: got 'udp', expected one of inproc, zenoh$"),
    ({"link": "inproc", "connect": ["tcp/127.0.0.1:7447"]}, wmr_cosim.ControllerOptionError,
     r"^--connect: got \['tcp/127\.0\.0\.1:7447'\], expected nothing with --link inproc"),
    ({"link": "zenoh", "connect": "127.0.0.1:7447"}, wmr_cosim.ControllerOptionError,
     r"^--connect: got '127\.0\.0\.1:7447', expected a Zenoh endpoint"),
    ({"service_id": "lab/1"}, wmr_cosim.ControllerOptionError, r"^--service-id: got 'lab/1', expected letters"),
    ({"link": "zenoh", "control_timeout": 0}, wmr_cosim.ControllerOptionError, r"^--control-timeout: got 0"),
    ({"zenoh_config": "/nonexistent/client.json5"}, wmr_cosim.ControllerOptionError,
     r"^--zenoh-config: got '/nonexistent/client\.json5', expected a Zenoh JSON5 file it can read "
     r"\(No such file or directory\)$"),
    ({"link": "ros2", "mode": "lockstep"}, wmr_cosim.ScenarioError,
     r"paper_c1\.toml: simulation\.mode \(--mode\): got 'lockstep', expected 'realtime' with --link ros2$"),
    ({"link": "ros2", "ros2_domain": 233}, wmr_cosim.ControllerOptionError,
     r"^--ros2-domain: got 233, expected an integer 0\.\.232$"),
    ({"record": "mcap"}, wmr_cosim.ScenarioError, r"^--record: got 'mcap' without an output directory, expected out$"),
    ({"record": "bag", "out": "x"}, wmr_cosim.ScenarioError, r"^--record: got 'bag', expected 'mcap' or None$"),
])
def test_bad_input_raises_the_errors_of_the_cli(kwargs, error, match):
    with pytest.raises(error, match=match):
        wmr_cosim.run(SCENARIOS / "paper_c1.toml", **kwargs)


@pytest.mark.parametrize("call, error, match", [
    (lambda: wmr_cosim.load_scenario(SCENARIOS / "missing.toml"), wmr_cosim.ScenarioError,
     r"missing\.toml: file: got .*, expected a readable TOML file"),
    (lambda: wmr_cosim.scenario_from_dict({"robot": {"l": -1.0}}), wmr_cosim.ScenarioError,
     r"^<scenario>: robot\.l: got -1\.0"),
    (lambda: wmr_cosim.scenario_from_dict({"simulation": 3}, overrides={"simulation.step": 0.01}),
     wmr_cosim.ScenarioError, r"^<scenario>: simulation: got 3, expected a table$"),
    (lambda: wmr_cosim.run(42), TypeError, r"^scenario: got int, expected a Scenario, a file path or a dict$"),
    (lambda: wmr_cosim.run(SCENARIOS / "paper_c1.toml", overrides={"simulation.duration": 0.01})["e_q"],
     KeyError, r"'e_q' is not a column; expected one of time, x, y"),
])
def test_loading_and_reading_errors_name_what_is_wrong(call, error, match):
    with pytest.raises(error, match=match):
        call()


def test_no_service_raises_with_the_id_the_endpoints_and_the_causes():
    with pytest.raises(wmr_cosim.NoControllerService) as caught:
        wmr_cosim.run(SCENARIOS / "paper_c1.toml", connect=["tcp/127.0.0.1:9", "tcp/127.0.0.1:10"],
                      service_id="lab", control_timeout=0.5)
    assert str(caught.value) == (
        "no controller service 'lab' answered on wmr/ctl/lab/control within 0.5 s (endpoints tried: "
        "tcp/127.0.0.1:9, tcp/127.0.0.1:10; likely causes: the service is not running, a wrong endpoint, "
        "or its TLS certificate or credentials were refused)")
    assert caught.value.service_id == "lab" and caught.value.endpoints == ("tcp/127.0.0.1:9", "tcp/127.0.0.1:10")
    assert isinstance(caught.value, wmr_cosim.ControllerTimeout)


def test_reproduce_as_a_function_returns_the_six_runs_and_writes_the_table(tmp_path):
    results = wmr_cosim.reproduce(tmp_path / "rep", overrides={"simulation.duration": 0.3})
    assert set(results) == {(k, c) for k in ("hc", "ftc", "fc") for c in ("c1", "c2")}
    for (kind, case), result in results.items():
        assert result.status == "ok" and result.metrics["controller"] == kind
        assert result.scenario.controller_kind == kind and len(result["e_y"]) == 300
        assert result.out_dir == tmp_path / "rep" / "runs" / f"{kind}_{case}"
    assert "| HC C2 | ok |" in (tmp_path / "rep" / "table1.md").read_text()
    # HC and FC are different laws: different errors on the same case
    assert not np.array_equal(results[("hc", "c2")]["e_y"], results[("fc", "c2")]["e_y"])


def test_sweep_as_a_function_gives_the_metrics_of_single_runs(tmp_path):
    sweep_file = tmp_path / "kinds.toml"
    sweep_file.write_text(f'base = "{(SCENARIOS / "paper_c1.toml").as_posix()}"\n'
                          '[set]\n"simulation.duration" = 0.2\n'
                          '[[axis]]\nkey = "controller.kind"\nvalues = ["hc", "fc"]\n')
    result = wmr_cosim.sweep(sweep_file, tmp_path / "out", workers=1)
    assert isinstance(result, wmr_cosim.SweepResult) and result.complete and result.failed == 0
    assert (tmp_path / "out" / "runs.csv").is_file()
    for record in result.records:
        kind = record["values"]["controller.kind"]
        single = wmr_cosim.run(SCENARIOS / "paper_c1.toml", overrides={"simulation.duration": 0.2,
                                                                        "controller.kind": kind})
        assert record["metrics"]["iae_paper"] == single.metrics["iae_paper"], kind


def test_reproduce_refuses_the_ros2_link_and_sweep_a_record_without_runs(tmp_path):
    with pytest.raises(wmr_cosim.ControllerOptionError, match=r"^--link: got 'ros2', expected inproc or zenoh"):
        wmr_cosim.reproduce(tmp_path / "rep", link="ros2")
    with pytest.raises(wmr_cosim.SweepError, match=r"^--record: got mcap without --keep-runs, expected --keep-runs"):
        wmr_cosim.sweep(SCENARIOS / "sweeps" / "noise_beyond.toml", tmp_path / "sweep", record="mcap")
    assert not (tmp_path / "rep").exists() and not (tmp_path / "sweep").exists()


def test_run_records_an_mcap_bag_of_every_step(tmp_path):
    from mcap.reader import make_reader

    result = wmr_cosim.run(SCENARIOS / "paper_c1.toml", overrides={"simulation.duration": 0.1}, out=tmp_path,
                           record="mcap", figures=False)
    with open(tmp_path / "run.mcap", "rb") as handle:
        summary = make_reader(handle).get_summary()
    assert result.status == "ok" and summary.statistics.message_count == 7 * 100 + 1   # as tests/test_mcap.py


def test_a_bad_sweep_raises_a_sweep_error_naming_the_file(tmp_path):
    sweep_file = tmp_path / "bad.toml"
    sweep_file.write_text('base = "nowhere.toml"\n[[axis]]\nkey = "controller.kind"\nvalues = ["hc"]\n')
    with pytest.raises(wmr_cosim.SweepError, match=r"bad\.toml: base: got"):
        wmr_cosim.sweep(sweep_file, tmp_path / "out")


def _documented_parameters(doc: str) -> dict[str, str]:
    """numpydoc ``Parameters``: each name (``a, b : type`` lines give several) -> its entry's text."""
    section = doc.split("Parameters\n----------\n", 1)[1]
    section = re.split(r"\n\n[A-Z]\w+\n-+\n", section, maxsplit=1)[0]
    entries: dict[str, str] = {}
    for block in re.split(r"\n(?=\S)", section):
        header = block.split("\n", 1)[0]
        for name in header.split(" : ", 1)[0].split(", "):
            entries[name.strip()] = block
    return entries


@pytest.mark.parametrize("function", [wmr_cosim.run, wmr_cosim.reproduce, wmr_cosim.sweep, wmr_cosim.as_scenario])
def test_every_parameter_is_typed_and_documented_with_its_default(function):
    hints = typing.get_type_hints(function)
    entries = _documented_parameters(inspect.getdoc(function))
    for name, parameter in inspect.signature(function).parameters.items():
        assert name in hints, f"{function.__name__}({name}) has no type"
        assert name in entries, f"{function.__name__}({name}) is not documented"
        has_default = parameter.default is not inspect.Parameter.empty
        if has_default and "As :func:" not in entries[name]:
            header = entries[name].split("\n", 1)[0]
            # numpydoc: "optional" says the default is None
            assert "default" in header or (parameter.default is None and "optional" in header), \
                f"{function.__name__}({name}): default not given"
    assert "return" in hints


def _worked_example() -> str:
    text = (ROOT / "docs" / "api.md").read_text(encoding="utf-8")
    section = text.split("## Worked example", 1)[1]
    match = re.search(r"```python\n(.*?)```", section, re.DOTALL)
    assert match, "docs/api.md has no python block under '## Worked example'"
    return match.group(1)


def test_the_worked_example_of_docs_api_md_runs(tmp_path, monkeypatch, capsys):
    import matplotlib

    matplotlib.use("Agg")
    (tmp_path / "scenarios").symlink_to(SCENARIOS)      # the example runs from a clone's root
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(_worked_example(), str(ROOT / "docs" / "api.md"), "exec"), namespace)
    printed = capsys.readouterr().out.splitlines()
    doc = (ROOT / "docs" / "api.md").read_text(encoding="utf-8").replace("\n", " ")
    assert len(printed) == 2 and all(f"`{line}`" in doc for line in printed), printed   # the doc shows its output
    figure = tmp_path / "c2_e_y.png"
    assert figure.is_file() and figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and figure.stat().st_size > 10_000
    results = namespace["results"]
    hc, fc = results["hc"]["e_y"], results["fc"]["e_y"]
    assert len(hc) == len(fc) == 20_000
    assert np.isfinite(hc).all() and np.isfinite(fc).all()
    assert not np.array_equal(hc, fc)
    # the paper's C2 finding the figure shows: HC holds e_y far smaller than FC
    assert np.abs(hc).sum() < np.abs(fc).sum()


def test_the_cli_is_a_thin_layer_over_the_api():
    """``wmr-cosim run | reproduce | sweep`` call wmr_cosim; only the API reaches the machinery."""
    import ast

    tree = ast.parse((ROOT / "wmr_cosim" / "cli.py").read_text(encoding="utf-8"))
    imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module} \
        | {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    assert "wmr_cosim" in imported
    machinery = {"master", "links", "reproduce", "sweep", "figures", "plant"}
    assert not {m for m in imported if m.rsplit(".", 1)[-1] in machinery}, imported
