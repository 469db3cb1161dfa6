"""The layers hold: import contracts, a zenoh-less in-process bench, a controller host's dependencies.

``orchestration`` and ``wmr_cosim`` use ``controller_service`` and ``plant_fmu``, never the reverse
(pyproject.toml's ``[tool.importlinter]`` contracts); the in-process link, a sweep of in-process
runs and ``wmr_cosim.run(link="inproc")`` import and run with zenoh unimportable; the base
package's dependencies are exactly what ``controller_service`` imports.
"""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
import tomllib
from importlib.metadata import packages_distributions
from pathlib import Path

import grimp

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("plant_fmu", "controller_service", "orchestration", "wmr_cosim")


def _normalized(name: str) -> str:
    """A distribution name as PEP 503 compares them (``tomli_w`` is ``tomli-w``)."""
    return re.sub(r"[-_.]+", "-", name).lower()


def _requirement_name(spec: str) -> str:
    return _normalized(re.split(r"[<>=!~;\[ ]", spec, maxsplit=1)[0])


def _blocked_site(tmp_path: Path, modules) -> Path:
    """A folder that, first on PYTHONPATH, makes ``modules`` not installed in every process started with it.

    Its ``sitecustomize`` puts a finder first on ``sys.meta_path`` that refuses them, as an
    environment without them would (``importlib.util.find_spec`` fails too).
    """
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(textwrap.dedent(f'''
        import sys

        BLOCKED = {sorted(modules)!r}


        class NotInstalled:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ModuleNotFoundError(f"No module named {{name!r}} (this test blocks it)", name=name)
                return None


        sys.meta_path.insert(0, NotInstalled())
    '''))
    return site


def test_the_import_contracts_are_kept():
    lint = Path(sys.executable).with_name("lint-imports")
    completed = subprocess.run([str(lint), "--config", str(ROOT / "pyproject.toml")], cwd=ROOT, capture_output=True,
                               text=True, timeout=300)
    assert completed.returncode == 0, completed.stdout + completed.stderr
    assert "0 broken" in completed.stdout


def test_no_arrow_from_controller_service_up_and_no_cycle_between_the_parts():
    graph = grimp.build_graph(*PACKAGES)
    up = [(m, i) for m in graph.find_descendants("controller_service") | {"controller_service"}
          for i in graph.find_modules_directly_imported_by(m) if i.split(".")[0] in ("orchestration", "wmr_cosim",
                                                                                   "plant_fmu")]
    assert up == []
    for lower, upper in (("controller_service", "orchestration"), ("orchestration", "wmr_cosim"),
                         ("plant_fmu", "orchestration")):
        assert not graph.chain_exists(importer=lower, imported=upper, as_packages=True), (lower, upper)


def test_the_base_package_depends_on_what_the_controller_service_imports():
    """A controller host installs the base package (docs/deployment.md): it must be enough, and no more."""
    graph = grimp.build_graph(*PACKAGES, include_external_packages=True)
    imported = set()
    for module in graph.find_descendants("controller_service") | {"controller_service"}:
        for other in graph.find_modules_directly_imported_by(module):
            top = other.split(".")[0]
            if top not in PACKAGES and top not in sys.stdlib_module_names:
                if (module, top) != ("controller_service.design", "control"):   # wmr-cosim design only
                    imported.add(top)
    distributions = packages_distributions()
    needed = {_normalized(distributions[top][0]) for top in imported}
    declared = {_requirement_name(spec) for spec in tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "dependencies"]}
    assert needed == declared


NO_ZENOH_RUN = textwrap.dedent('''
    import sys
    from pathlib import Path

    import wmr_cosim
    from orchestration.links import InprocLink

    if __name__ == "__main__":
        out = Path(sys.argv[1])
        base = Path(sys.argv[2])
        result = wmr_cosim.run(base, link="inproc", overrides={"simulation.duration": 0.2}, out=out / "run")
        assert result.status == "ok" and result.metrics["steps"] == 200, result.metrics
        sweep = out / "sweep.toml"
        sweep.write_text(f'base = "{base}"\\n[set]\\n"simulation.duration" = 0.2\\n'
                         '[[axis]]\\nkey = "controller.kind"\\nvalues = ["hc", "fc"]\\n')
        campaign = wmr_cosim.sweep(sweep, out / "sweep", workers=2, progress=False)
        assert campaign.complete and campaign.failed == 0 and len(campaign.records) == 2, campaign.records
        assert "zenoh" not in sys.modules
        print("ran without zenoh")
''')


def test_the_in_process_bench_runs_with_zenoh_unimportable(tmp_path):
    script = tmp_path / "no_zenoh.py"
    script.write_text(NO_ZENOH_RUN)
    env = {"PYTHONPATH": str(_blocked_site(tmp_path, ["zenoh"])), "PATH": "/usr/bin:/bin"}
    # the check itself: zenoh really is unimportable in such a process
    probe = subprocess.run([sys.executable, "-c", "import zenoh"], env=env, capture_output=True, text=True, timeout=60)
    assert probe.returncode != 0 and "No module named 'zenoh' (this test blocks it)" in probe.stderr
    completed = subprocess.run([sys.executable, str(script), str(tmp_path / "out"),
                                str(ROOT / "scenarios" / "paper_c2.toml")], cwd=ROOT, env=env, capture_output=True,
                               text=True, timeout=600)
    assert completed.returncode == 0, completed.stderr[-3000:]
    assert "ran without zenoh" in completed.stdout
    cli = subprocess.run([sys.executable, "-m", "wmr_cosim", "run", str(ROOT / "scenarios" / "paper_c1.toml"),
                          "--link", "inproc", "--no-figures", "--set", "simulation.duration=0.1",
                          "--out", str(tmp_path / "cli")], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=300)
    assert cli.returncode == 0, cli.stderr[-3000:]



def test_the_bench_extra_is_what_wmr_cosim_checks_for():
    from wmr_cosim.cli import BENCH_MODULES

    extra = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["bench"]
    assert set(BENCH_MODULES.values()) == {_requirement_name(spec) for spec in extra}
    distributions = packages_distributions()
    for module, distribution in BENCH_MODULES.items():
        assert distribution in {_normalized(d) for d in distributions[module]}, module


def test_a_controller_host_serves_and_wmr_cosim_says_what_it_lacks(tmp_path):
    """With only the base package (the bench's modules unimportable), wmr-controller serves; wmr-cosim refuses clearly."""
    from wmr_cosim.cli import BENCH_MODULES

    env = {"PYTHONPATH": str(_blocked_site(tmp_path, BENCH_MODULES)), "PATH": "/usr/bin:/bin"}
    refused = subprocess.run([sys.executable, "-m", "wmr_cosim", "run", str(ROOT / "scenarios" / "paper_c1.toml"),
                              "--out", str(tmp_path / "out")], cwd=ROOT, env=env, capture_output=True, text=True,
                             timeout=120)
    assert refused.returncode == 2, refused.stderr[-2000:]
    assert refused.stderr.startswith("wmr-cosim: the bench's dependencies are not installed (missing: fmpy, ")
    assert "pip install 'wmr-cosim[bench]'" in refused.stderr and "Traceback" not in refused.stderr
    assert not (tmp_path / "out").exists()
    version = subprocess.run([sys.executable, "-m", "wmr_cosim", "--version"], cwd=ROOT, env=env,
                             capture_output=True, text=True, timeout=120)
    assert version.returncode == 0 and version.stdout.startswith("wmr-cosim ")
    from orchestration.links import free_loopback_port

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    service = subprocess.Popen([sys.executable, "-m", "controller_service", "--listen", endpoint,
                                "--exit-on-stdin-eof"], cwd=ROOT, env=env, stdin=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        ready = service.stderr.readline()
        while ready and "wmr-controller ready" not in ready:
            ready = service.stderr.readline()
        assert "wmr-controller ready" in ready
        health = subprocess.run([sys.executable, "-m", "controller_service.health", "--connect", endpoint],
                                cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
        assert health.returncode == 0, health.stderr[-2000:]
        assert '"open_sessions": 0' in health.stdout
    finally:
        service.stdin.close()
        service.wait(timeout=30)
