"""User control laws: naming, refusals, the service's allow list, every link.

The example law of ``examples/laws/`` is used throughout; the laws that fail on purpose are
written into temporary folders by the tests, each under a module name of its own (a module
is imported once per process).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from _zenoh_helpers import GEOMETRY, H, bits, client_config, closed_loop, control, running_service
from controller_service.laws import DIAGNOSTIC_FIELDS, ENTRY_POINT_GROUP, LawSpecError, resolve_law
from controller_service.protocol import PROTOCOL_VERSION
from wmr_cosim.cli import main as cli_main
from orchestration.links import InprocLink, LinkError, ZenohLink, law_service_arguments, open_zenoh_session
from orchestration.run import run_scenario
from orchestration.recorders.timeseries import read_timeseries
from orchestration.scenario import ScenarioError, load_scenario
from orchestration.campaigns import run_sweep

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples" / "laws"
EXAMPLE_SCENARIO = EXAMPLES / "lookahead.toml"
EXAMPLE_KIND = "wmr_example_laws.lookahead:LookAheadTracker"

#: A minimal valid law; ``{body}`` is its step, ``{extra}`` more module code.
LAW_SOURCE = '''
from dataclasses import dataclass
from controller_service.laws import ControlLaw

{extra}

@dataclass(frozen=True)
class Gains:
    k: float = 1.0


class Law(ControlLaw):
    kind = "{short}"
    Gains = Gains

    def reset(self):
        pass

    def step(self, k, q, ref):
        {body}
'''


def write_law(folder: Path, template: str = LAW_SOURCE, *, body: str = "return 1.0, 0.0", extra: str = "",
              short: str = "tmp") -> str:
    """Write a law module with a unique name into ``folder``; returns the module name."""
    name = f"user_law_{uuid.uuid4().hex[:12]}"
    text = template.format(body=body, extra=extra, short=short)
    (folder / f"{name}.py").write_text(textwrap.dedent(text), encoding="utf-8")
    return name


def write_scenario(folder: Path, kind, gains: dict | str | None = None, duration: float = 0.05) -> Path:
    """A scenario file in ``folder``: ``gains`` a table, or TOML text for ``controller.gains`` itself."""
    controller = f"[controller]\nkind = {json.dumps(kind)}\n"
    if isinstance(gains, str):
        controller += f"gains = {gains}\n"
    elif gains:
        controller += "[controller.gains]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in gains.items())
    path = folder / f"scenario_{uuid.uuid4().hex[:8]}.toml"
    path.write_text(f"[simulation]\nduration = {duration}\n{controller}", encoding="utf-8")
    return path


# -- 1. naming a law, and every refusal with its message -----------------------------------------

ABSTRACT = LAW_SOURCE[:LAW_SOURCE.index("    def step")]
REQUIRED_GAIN = LAW_SOURCE.replace("k: float = 1.0", "k: float")
NO_GAINS_DATACLASS = LAW_SOURCE.replace("    Gains = Gains", "    Gains = dict")
NO_KIND = LAW_SOURCE.replace('    kind = "{short}"\n', "")
RESET_RAISES = LAW_SOURCE.replace("    def reset(self):\n        pass",
                                  "    def reset(self):\n        raise TypeError('reset needs a map')")

# (id, module template or None for no module, its extra code, kind ({mod}: the module), gains,
#  the message after "FILE: ")
BAD_LAWS = [
    ("path_with_two_colons", None, "", "a:b:c", None,
     r"controller\.kind: got 'a:b:c', expected an import path 'package\.module:ClassName'"),
    ("path_without_class", LAW_SOURCE, "", "{mod}:", None,
     r"controller\.kind: got '{mod}:', expected an import path 'package\.module:ClassName'"),
    ("path_not_identifiers", None, "", "1st.module:Law", None,
     r"controller\.kind: got '1st\.module:Law', expected an import path 'package\.module:ClassName'"),
    ("missing_module", None, "", "no_such_module_zq:Law", None,
     r"controller\.kind: got 'no_such_module_zq:Law', expected an importable module: "
     r"no module 'no_such_module_zq' in .+, the Python path"),
    ("missing_attribute", LAW_SOURCE, "", "{mod}:Nope", None,
     r"controller\.kind: got '{mod}:Nope', expected module '{mod}' to define 'Nope'"),
    ("a_function", LAW_SOURCE, "def helper():\n    pass", "{mod}:helper", None,
     r"controller\.kind: got '{mod}:helper', expected a ControlLaw subclass \(controller_service\.laws\.ControlLaw\), "
     r"'{mod}:helper' is a function"),
    ("a_class_not_a_law", LAW_SOURCE, "", "{mod}:Gains", None,
     r"controller\.kind: got '{mod}:Gains', expected a ControlLaw subclass .*, '{mod}:Gains' is the class Gains"),
    ("abstract_law", ABSTRACT, "", "{mod}:Law", None,
     r"controller\.kind: got '{mod}:Law', expected a ControlLaw that implements every method, "
     r"'{mod}:Law' does not implement step"),
    ("no_gains_dataclass", NO_GAINS_DATACLASS, "", "{mod}:Law", None,
     r"controller\.kind: got '{mod}:Law', expected a ControlLaw with a Gains dataclass, '{mod}:Law'\.Gains is "
     r"<class 'dict'>"),
    ("no_kind", NO_KIND, "", "{mod}:Law", None,
     r"controller\.kind: got '{mod}:Law', expected a ControlLaw with a kind .*'{mod}:Law'\.kind is None"),
    ("import_raises", LAW_SOURCE, "raise RuntimeError('no licence server')", "{mod}:Law", None,
     r"controller\.kind: got '{mod}:Law', expected a law whose module imports cleanly: importing '{mod}' raised "
     r"RuntimeError: no licence server"),
    ("import_of_a_missing_dependency", LAW_SOURCE, "import no_such_dependency_zq", "{mod}:Law", None,
     r"controller\.kind: got '{mod}:Law', expected a law whose module imports cleanly: importing '{mod}' "
     r"raised ModuleNotFoundError: No module named 'no_such_dependency_zq'"),
    ("unknown_name", None, "", "pid", None,
     r"controller\.kind: got 'pid', expected one of 'hc', 'fc', 'ftc', an import path 'package\.module:ClassName' or a "
     r"law registered under the entry-point group 'wmr_cosim\.laws' \(registered: "),
    ("not_a_string", None, "", 3, None, r"controller\.kind: got 3, expected one of 'hc', 'fc', 'ftc', an import path"),
    ("unknown_gain", LAW_SOURCE, "", "{mod}:Law", {"zz": 1.0},
     r"controller\.gains\.zz: unknown gain for tmp, expected one of k$"),
    ("gain_not_a_number", LAW_SOURCE, "", "{mod}:Law", {"k": "fast"},
     r"controller\.gains\.k: got 'fast', expected a finite number"),
    ("gain_not_positive", LAW_SOURCE, "", "{mod}:Law", {"k": -1.0}, r"controller\.gains\.k: got -1\.0, expected > 0"),
    ("required_gain_missing", REQUIRED_GAIN, "", "{mod}:Law", None,
     r"controller\.gains\.k: got nothing, expected a number \(tmp has no default for it\)"),
    ("gains_not_a_table", LAW_SOURCE, "", "{mod}:Law", "3", r"controller\.gains: got 3, expected a table$"),
    ("the_law_refuses_a_gain", None, "", EXAMPLE_KIND, {"k1": 2000.0},
     r"controller\.gains\.k1: got 2000\.0, expected < 1000 \(k h < 1 at h = 1 ms\)"),
    ("the_law_cannot_be_built", RESET_RAISES, "", "{mod}:Law", None,
     r"controller\.kind: got '{mod}:Law', expected a law that can be built with these gains "
     r"\(TypeError: reset needs a map\)"),
]


@pytest.mark.parametrize("template, extra, kind, gains, match", [case[1:] for case in BAD_LAWS],
                         ids=[case[0] for case in BAD_LAWS])
def test_a_bad_law_or_gain_is_refused_naming_file_and_key(tmp_path, monkeypatch, template, extra, kind, gains,
                                                          match):
    module = write_law(tmp_path, template, extra=extra) if template is not None else "no module"
    if isinstance(kind, str):
        kind = kind.replace("{mod}", module)
    monkeypatch.syspath_prepend(str(EXAMPLES))   # the example law, for its own gain check
    path = write_scenario(tmp_path, kind, gains)
    with pytest.raises(ScenarioError, match="^" + re.escape(str(path)) + ": " + match.replace("{mod}", module)):
        load_scenario(path)


def test_a_bad_law_exits_2_from_the_cli_before_anything_runs(tmp_path, capsys):
    path = write_scenario(tmp_path, "no_such_module_zq:Law")
    out = tmp_path / "out"
    assert cli_main(["run", str(path), "--out", str(out), "--link", "inproc"]) == 2
    assert re.search(r"wmr-cosim: .+: controller\.kind: got 'no_such_module_zq:Law', expected an importable module",
                     capsys.readouterr().err)
    assert not out.exists()


def test_a_failed_resolution_is_not_remembered(tmp_path):
    """A law fixed on disk resolves on the next try: only successes are cached."""
    name = f"user_law_{uuid.uuid4().hex[:12]}"
    (tmp_path / f"{name}.py").write_text("raise RuntimeError('half written')\n", encoding="utf-8")
    with pytest.raises(LawSpecError, match="half written"):
        resolve_law(f"{name}:Law", search_path=[tmp_path])
    sys.modules.pop(name, None)
    (tmp_path / f"{name}.py").write_text(LAW_SOURCE.format(body="return 1.0, 0.0", extra="", short="tmp"),
                                         encoding="utf-8")
    assert resolve_law(f"{name}:Law", search_path=[tmp_path]).kind == "tmp"


def test_a_law_on_the_python_path_is_found_from_a_scenario_elsewhere(tmp_path, monkeypatch):
    (tmp_path / "lib").mkdir()
    (tmp_path / "scenarios").mkdir()
    module = write_law(tmp_path / "lib", short="from_path")
    path = write_scenario(tmp_path / "scenarios", f"{module}:Law")
    with pytest.raises(ScenarioError, match=f"no module '{module}' in"):
        load_scenario(path)
    monkeypatch.syspath_prepend(str(tmp_path / "lib"))
    assert load_scenario(path).law_class().kind == "from_path"


def test_the_scenario_folder_is_on_the_path_only_while_importing(tmp_path):
    before = list(sys.path)
    module = write_law(tmp_path)
    assert resolve_law(f"{module}:Law", search_path=[tmp_path]).__module__ == module
    assert sys.path == before


def _fake_distribution(folder: Path, entry_points: str) -> Path:
    """An installed distribution, as pip leaves it: a .dist-info with METADATA and entry_points.txt."""
    name = f"wmr_test_laws_{uuid.uuid4().hex[:8]}"
    info = folder / f"{name}-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n", encoding="utf-8")
    (info / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\n{entry_points}\n", encoding="utf-8")
    return folder


def test_an_entry_point_name_resolves_to_the_registered_law(tmp_path, monkeypatch):
    name = f"lookahead_{uuid.uuid4().hex[:6]}"
    site = _fake_distribution(tmp_path / "site", f"{name} = {EXAMPLE_KIND}")
    monkeypatch.syspath_prepend(str(EXAMPLES))
    monkeypatch.syspath_prepend(str(site))
    by_name = load_scenario(write_scenario(tmp_path, name, {"k1": 3.0}, duration=0.3))
    by_path = load_scenario(write_scenario(tmp_path, EXAMPLE_KIND, {"k1": 3.0}, duration=0.3))
    assert by_name.law_class() is by_path.law_class()
    a = run_scenario(by_name, tmp_path / "a", InprocLink())
    b = run_scenario(by_path, tmp_path / "b", InprocLink())
    assert a.status == b.status == "ok"
    assert a.metrics["iae"] == b.metrics["iae"]


def test_an_entry_point_that_fails_to_load_is_refused(tmp_path, monkeypatch):
    module = write_law(tmp_path, extra="raise ImportError('needs a GPU')")
    name = f"broken_{uuid.uuid4().hex[:6]}"
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.syspath_prepend(str(_fake_distribution(tmp_path / "site", f"{name} = {module}:Law")))
    path = write_scenario(tmp_path, name)
    with pytest.raises(ScenarioError, match=re.escape(f"{path}: controller.kind: got '{name}', expected a law whose "
                                                      f"module imports cleanly: loading entry point '{module}:Law' of "
                                                      f"'wmr_cosim.laws' raised ImportError: needs a GPU")):
        load_scenario(path)


def test_the_embedded_service_is_allowed_the_scenarios_law_only():
    assert law_service_arguments("hc", "/anywhere") == []
    assert law_service_arguments(EXAMPLE_KIND, EXAMPLES) == ["--allow-law", EXAMPLE_KIND, "--law-path", str(EXAMPLES)]


# -- 2. the service serves only what its operator allowed -----------------------------------------

@pytest.fixture(scope="module")
def law_dir(tmp_path_factory):
    """Laws for the service tests: one whose import leaves a mark, one raising at k = 5, one with bad diagnostics."""
    folder = tmp_path_factory.mktemp("laws")
    marker = folder / "imported.marker"
    side_effect = write_law(folder, extra=f"from pathlib import Path\nPath({str(marker)!r}).write_text('imported')")
    raising = write_law(folder, short="raising",
                        body="if k == 5:\n            raise RuntimeError('lost the map')\n        return 1.0, 0.0")
    short_diag = write_law(folder, short="short_diag",
                           body="self.diagnostics = (1.0, 2.0, 3.0)\n        return 1.0, 0.0")
    return {"folder": folder, "marker": marker, "side_effect": f"{side_effect}:Law", "raising": f"{raising}:Law",
            "short_diag": f"{short_diag}:Law"}


@pytest.fixture(scope="module")
def allowed_service(law_dir):
    """A service allowed the example law and the two failing laws, not the side-effect one."""
    args = ["--allow-law", EXAMPLE_KIND, "--law-path", str(EXAMPLES), "--law-path", str(law_dir["folder"]),
            "--allow-law", law_dir["raising"], "--allow-law", law_dir["short_diag"]]
    with running_service(extra_args=args) as service:
        with open_zenoh_session(client_config(service.endpoint)) as session:
            yield service, session


def test_an_allowed_user_law_over_zenoh_is_bit_identical_to_in_process(allowed_service, monkeypatch):
    service, session = allowed_service
    monkeypatch.syspath_prepend(str(EXAMPLES))
    with ZenohLink(session, service.service_id) as remote, InprocLink() as local:
        remote.open(kind=EXAMPLE_KIND, gains={"k1": 3.0, "k2": 6.0}, geometry=GEOMETRY, h=H)
        local.open(kind=EXAMPLE_KIND, gains={"k1": 3.0, "k2": 6.0}, geometry=GEOMETRY, h=H)
        over_zenoh = closed_loop(remote, 500)
        in_process = closed_loop(local, 500)
    assert bits(over_zenoh) == bits(in_process)
    diag = np.array([d for _, _, d in in_process])
    has = {DIAGNOSTIC_FIELDS.index(n) for n in ("x1", "x3", "u1", "u2")}
    assert all(np.isfinite(diag[:, i]).all() == (i in has) for i in range(len(DIAGNOSTIC_FIELDS)))
    assert all(np.isnan(diag[:, i]).all() for i in range(len(DIAGNOSTIC_FIELDS)) if i not in has)


def test_a_law_not_allowed_is_unknown_law_and_nothing_is_imported(allowed_service, law_dir):
    service, session = allowed_service
    for kind in (law_dir["side_effect"], "os:system", "pid"):
        request = {"op": "open", "version": PROTOCOL_VERSION, "controller": {"kind": kind}, "h": H}
        reply = control(session, service.service_id, json.dumps(request))
        assert reply["ok"] is False
        assert reply["error"]["code"] == "unknown_law" and reply["error"]["field"] == "controller.kind"
        assert reply["error"]["message"].startswith(f"got {kind!r}, expected one of the laws this service's operator "
                                                    f"allowed: 'hc', 'fc', 'ftc', {EXAMPLE_KIND!r}")
        assert f"--allow-law {kind}" in reply["error"]["message"]
    assert not law_dir["marker"].exists()
    health = control(session, service.service_id, json.dumps({"op": "health"}))
    assert health["laws"] == ["hc", "fc", "ftc", EXAMPLE_KIND, law_dir["raising"], law_dir["short_diag"]]
    # the side effect is observable: importing the module does leave the mark
    resolve_law(law_dir["side_effect"], search_path=[law_dir["folder"]])
    assert law_dir["marker"].read_text() == "imported"


def test_the_link_reports_unknown_law_naming_the_kind(service, zsession):
    """The module's built-ins-only service refuses the example law itself."""
    with pytest.raises(LinkError, match=r"^controller\.kind: got 'wmr_example_laws\.lookahead:LookAheadTracker', "
                                        r"expected one of the laws this service's operator allowed: 'hc', 'fc', "
                                        r"'ftc' \(a user law needs `wmr-controller --allow-law ") as caught:
        with ZenohLink(zsession, service.service_id) as link:
            link.open(kind=EXAMPLE_KIND, gains=None, geometry=GEOMETRY, h=H)
    assert caught.value.code == "unknown_law" and caught.value.field == "controller.kind"


@pytest.mark.parametrize("args, match", [
    (["--allow-law", "no_such_module_zq:Law"],
     r"--allow-law: controller\.kind: got 'no_such_module_zq:Law', expected an importable module"),
    (["--allow-law", "pid"], r"--allow-law: controller\.kind: got 'pid', expected one of 'hc', 'fc', 'ftc'"),
    (["--law-path", "/no/such/folder"], r"--law-path: got '/no/such/folder', expected an existing folder"),
])
def test_the_service_refuses_a_bad_allowed_law_at_startup(args, match):
    done = subprocess.run([sys.executable, "-m", "controller_service", "--listen", "tcp/127.0.0.1:0", *args],
                          capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert done.returncode == 2
    assert re.search(match, done.stderr), done.stderr


def test_an_entry_point_name_can_be_allowed_on_the_service(tmp_path, monkeypatch):
    name = f"lookahead_{uuid.uuid4().hex[:6]}"
    site = _fake_distribution(tmp_path / "site", f"{name} = {EXAMPLE_KIND}")
    monkeypatch.setenv("PYTHONPATH", ":".join([str(site), str(EXAMPLES), str(REPO)]))
    monkeypatch.syspath_prepend(str(EXAMPLES))
    with running_service(extra_args=["--allow-law", name]) as service:
        with open_zenoh_session(client_config(service.endpoint)) as session:
            with ZenohLink(session, service.service_id) as remote, InprocLink() as local:
                remote.open(kind=name, gains=None, geometry=GEOMETRY, h=H)
                local.open(kind=EXAMPLE_KIND, gains=None, geometry=GEOMETRY, h=H)
                assert bits(closed_loop(remote, 200)) == bits(closed_loop(local, 200))


# -- 3. a user law behaves as a built-in one everywhere --------------------------------------------

def _columns(path: Path) -> dict[str, np.ndarray]:
    series = read_timeseries(path)
    series.pop("rtt_us")   # the round trip is the one column that differs between links
    return series


def _assert_same_columns(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert list(a) == list(b)
    for name in a:
        assert a[name].tobytes() == b[name].tobytes(), f"column {name} differs"


def test_the_example_scenario_runs_in_process_and_over_zenoh_bit_identically(tmp_path, capsys):
    common = [str(EXAMPLE_SCENARIO), "--set", "simulation.duration=2", "--no-figures"]
    assert cli_main(["run", *common, "--out", str(tmp_path / "inproc"), "--link", "inproc"]) == 0
    assert cli_main(["run", *common, "--out", str(tmp_path / "zenoh")]) == 0   # the embedded service
    inproc, zenoh_ = _columns(tmp_path / "inproc" / "timeseries.csv"), _columns(tmp_path / "zenoh" / "timeseries.csv")
    _assert_same_columns(inproc, zenoh_)
    assert len(inproc["time"]) == 2000
    metrics = json.loads((tmp_path / "zenoh" / "metrics.json").read_text())
    assert metrics["status"] == "ok" and metrics["controller"] == EXAMPLE_KIND and metrics["link"] == "zenoh"
    assert metrics["final_position_error"] < 0.05   # it tracks
    # its diagnostics reach the CSV: the four it has, NaN for the six it has not
    for name in DIAGNOSTIC_FIELDS:
        assert (np.isfinite(inproc[name]).all() if name in ("x1", "x3", "u1", "u2") else np.isnan(inproc[name]).all())


def test_the_example_runs_on_a_deployed_service_only_with_allow_law(allowed_service, service, tmp_path, capsys):
    allowed, _ = allowed_service
    common = [str(EXAMPLE_SCENARIO), "--set", "simulation.duration=1", "--no-figures"]
    assert cli_main(["run", *common, "--out", str(tmp_path / "inproc"), "--link", "inproc"]) == 0
    assert cli_main(["run", *common, "--out", str(tmp_path / "allowed"), "--connect", allowed.endpoint,
                     "--service-id", allowed.service_id]) == 0
    _assert_same_columns(_columns(tmp_path / "inproc" / "timeseries.csv"),
                         _columns(tmp_path / "allowed" / "timeseries.csv"))
    # the module's service was started without --allow-law: the run is refused, and says why
    assert cli_main(["run", *common, "--out", str(tmp_path / "refused"), "--connect", service.endpoint,
                     "--service-id", service.service_id]) == 1
    metrics = json.loads((tmp_path / "refused" / "metrics.json").read_text())
    assert metrics["status"] == "controller_error" and metrics["steps"] == 0
    assert "expected one of the laws this service's operator allowed" in metrics["message"]
    assert f"--allow-law {EXAMPLE_KIND}" in metrics["message"]


@pytest.mark.parametrize("law, message", [
    ("raising", r"^the law '{kind}' raised at step k=5: RuntimeError: lost the map$"),
    ("short_diag", r"^the law '{kind}' raised at step k=0: ValueError: diagnostics has 3 fields, expected 10 "
                   r"\(x1, x2, x3, x4, sigma_hat1, sigma_hat2, u1, u2, u21, u22; NaN where the law has none\)$"),
])
def test_an_exception_in_a_user_law_is_a_law_error_on_both_links(allowed_service, law_dir, tmp_path, law, message):
    service, _ = allowed_service
    kind = law_dir[law]
    scenario_path = write_scenario(law_dir["folder"], kind, duration=0.05)
    pattern = message.replace("{kind}", re.escape(kind))
    steps = 5 if law == "raising" else 0
    documents = {}
    for name, link_args in (("inproc", ["--link", "inproc"]),
                            ("zenoh", ["--connect", service.endpoint, "--service-id", service.service_id])):
        out = tmp_path / name
        assert cli_main(["run", str(scenario_path), "--out", str(out), "--no-figures", *link_args]) == 1
        documents[name] = metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["status"] == "law_error", metrics
        assert re.search(pattern, metrics["message"]), metrics["message"]
        assert metrics["steps"] == steps
        assert len(read_timeseries(out / "timeseries.csv")["time"]) == steps   # what ran stays on disk
    assert documents["inproc"]["message"] == documents["zenoh"]["message"]


@pytest.mark.serial
def test_an_exception_in_a_user_law_is_a_law_error_in_real_time_too(allowed_service, law_dir):
    service, session = allowed_service
    with ZenohLink(session, service.service_id) as link:
        link.open(kind=law_dir["raising"], gains=None, geometry=GEOMETRY, h=H, timing="realtime", period=0.002)
        # The law raises from k = 5 on. k stops at 5 (each tick steps the law again on it), and the
        # next publish() raises the first error it got; repeating k = 5 instead would race a bad_k
        # against the tick's law_error when a loaded machine delays the tick.
        with pytest.raises(LinkError, match=r"raised at step k=5: RuntimeError: lost the map") as caught:
            for k in range(6):
                link.publish(k, (0.0, 0.0, 0.0, 0.0), (k * H, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
                time.sleep(0.005)
            time.sleep(0.3)
            link.publish(6, (0.0, 0.0, 0.0, 0.0), (6 * H, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        assert caught.value.code == "law_error"


def test_a_sweep_sweeps_a_user_law_in_worker_processes(tmp_path):
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(f'base = {json.dumps(str(EXAMPLE_SCENARIO))}\n[set]\n"simulation.duration" = 0.5\n'
                     f'[[axis]]\nkey = "controller.gains.k1"\nvalues = [2.0, 8.0]\n', encoding="utf-8")
    result = run_sweep(sweep, tmp_path / "out", workers=2, progress=False)
    records = sorted(result.records, key=lambda r: r["index"])
    assert [r["status"] for r in records] == ["ok", "ok"], [r["metrics"].get("message") for r in records]
    assert records[0]["metrics"]["iae"] != records[1]["metrics"]["iae"]
    # each equals the same run made here, in this process
    for record, k1 in zip(records, (2.0, 8.0)):
        scenario = load_scenario(EXAMPLE_SCENARIO, {"simulation.duration": 0.5, "controller.gains.k1": k1})
        assert run_scenario(scenario, None, InprocLink()).metrics["iae"] == record["metrics"]["iae"]
