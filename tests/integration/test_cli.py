"""Bad input on the command line: one line on stderr naming the file and key (or the argument),
exit code 2, no traceback.

The cases are bad copies of ``static_scenarios/two_link_hrc.toml`` (and of
``robots/two_link.toml`` with its URDF, referenced by the scenario as a spec path relative to the
scenario's folder) written into a temporary folder, and bad arguments. The cases of
:data:`SUBPROCESS` run ``python -m app.cli`` as a subprocess (a few at a time): one per kind of
input (a scenario file, a robot spec, a URDF, a missing file, an argument, the output folder,
each sub-command), so the real entry point is checked. The others call
:func:`app.cli.main.main` in this process with stdout and stderr captured (a subprocess spends
~3 s importing the planner to read one bad line: 50 of them took 55 s of the suite).
tests/unit/scenario/test_loader.py checks the loader's messages in detail; here the whole command
is checked.
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pytest

from planner.scenario.paths import ROBOTS_DIR, SCENARIOS_DIR

HRC = (SCENARIOS_DIR / "two_link_hrc.toml").read_text()
RRC = (SCENARIOS_DIR / "itri_rrc.toml").read_text()
SPEC = (ROBOTS_DIR / "two_link.toml").read_text()
URDF = (ROBOTS_DIR / "two_link.urdf").read_text()
JOINT2_LIMIT = 'lower="-3.14159265359" upper="3.14159265359" velocity="1.28"'


@dataclass(frozen=True)
class Result:
    returncode: int
    stdout: str
    stderr: str

    @property
    def lines(self) -> list[str]:
        return [line for line in self.stderr.splitlines() if line.strip()]


@dataclass(frozen=True)
class Case:
    """A command line; ``names`` must all appear in the one stderr line."""

    id: str
    make: Callable[[Path], tuple[list[str], list[str]]]  # folder -> (argv, names)


def _replace(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def scenario(old: str, new: str, *keys: str, source: str = HRC) -> Callable:
    """A bad copy of a scenario file; the message must name the file and ``keys``."""

    def make(folder: Path) -> tuple[list[str], list[str]]:
        path = folder / "bad.toml"
        path.write_text(_replace(source, old, new))
        return _run(path, folder), [str(path), *keys]

    return make


def robot(*keys: str, spec: tuple[str, str] | None = None, urdf: tuple[str, str] | None = None):
    """A scenario naming a bad copy of the two-link robot (spec and URDF) by a relative path; the
    message must name the scenario, the faulty file (spec or URDF) and ``keys``."""

    def make(folder: Path) -> tuple[list[str], list[str]]:
        rdir = folder / "robot"
        rdir.mkdir()
        spec_path, urdf_path = rdir / "two_link.toml", rdir / "two_link.urdf"
        spec_path.write_text(_replace(SPEC, *spec) if spec else SPEC)
        urdf_path.write_text(_replace(URDF, *urdf) if urdf else URDF)
        path = folder / "bad.toml"
        path.write_text(_replace(HRC, 'robot = "two_link"', 'robot = "robot/two_link.toml"'))
        faulty = spec_path if spec else urdf_path
        return _run(path, folder), [str(path), str(faulty), *keys]

    return make


def raw(name: str, content: bytes | None, *keys: str) -> Callable:
    """A file with raw bytes (None: a folder of that name)."""

    def make(folder: Path) -> tuple[list[str], list[str]]:
        path = folder / name
        if content is None:
            path.mkdir()
        else:
            path.write_bytes(content)
        return _run(path, folder), [str(path), *keys]

    return make


def args(*argv: str, names: tuple[str, ...]) -> Callable:
    def make(folder: Path) -> tuple[list[str], list[str]]:
        return [a.replace("{tmp}", str(folder)) for a in argv], list(names)

    return make


def _run(path: Path, folder: Path) -> list[str]:
    return ["run", str(path), "--steps", "2", "--out", str(folder / "out")]


FILE_CASES = [
    Case("toml-syntax", scenario("[params]", "[params", "TOML syntax error")),
    Case("missing-key", scenario("dt = 0.01", "", "dt: missing key")),
    Case("missing-nested-key", scenario('kind = "human"', "", "agents.kind: missing key")),
    Case("wrong-type-int", scenario("Tc = 3", 'Tc = "3"', "Tc: must be an integer")),
    Case("wrong-type-number", scenario("S_a = 1.0", "S_a = [1.0]", "params.S_a: must be a num")),
    Case(
        "wrong-type-list",
        scenario("q = [0.348482992377,", 'q = ["0.35",', "start.q: must be a 1-level"),
    ),
    Case("nan", scenario("k_dsi = 1.0", "k_dsi = nan", "params.k_dsi: must be finite")),
    Case("inf", scenario("dt = 0.01", "dt = inf", "dt: must be finite")),
    Case(
        "inf-in-list",
        scenario("center = [0.82, -0.18]", "center = [-inf, -0.18]", "agents.ellipsoids[0].center"),
    ),
    Case(
        "not-positive-definite",  # r⁻² overflows to inf: a degenerate matrix
        scenario(
            "radii = [0.06, 0.06]",
            "radii = [1e-200, 0.06]",
            "agents.ellipsoids[0]: agent matrix of body_1 is not positive definite",
        ),
    ),
    Case(
        "zero-agent-radius",
        scenario("radii = [0.06, 0.06]", "radii = [0.0, 0.06]", "agents.ellipsoids[0].radii"),
    ),
    Case("zero-k_msi", scenario("k_msi = 25.0", "k_msi = 0.0", "params.k_msi: must be within")),
    Case("Tc-beyond-horizon", scenario("Tc = 3", "Tc = 17", "Tc: must not exceed the horizon")),
    Case(
        "start-outside-limits",
        scenario("q = [0.348", "q = [4.348", "start.q: outside the joint limits"),
    ),
    Case("unknown-robot", scenario('robot = "two_link"', 'robot = "scara9"', "unknown robot")),
    Case(
        "unknown-master-robot",
        scenario(
            'robot = "itri_7dof"  #',
            'robot = "itri_9dof"  #',
            "agents.robot: unknown robot 'itri_9dof'",
            source=RRC,
        ),
    ),
    Case(
        "unreachable-goal",
        scenario(
            "position = [0.4, -0.3]", "position = [2.0, 0.0]", "goal.q: does not reproduce goal"
        ),
    ),
    Case("missing-robot-spec", scenario('robot = "two_link"', 'robot = "nope/r.toml"', "robot:")),
    Case("zero-link-radius", robot("ellipsoids[1].radii", spec=("[0.17, 0.08]", "[0.0, 0.08]"))),
    Case(
        "huge-link-origin",
        robot("ellipsoids[0].origin", spec=("[-0.16, 0.0, 0.0]", "[1e300, 0.0, 0.0]")),
    ),
    Case(
        "unknown-robot-key",
        robot("limits.jerk: unknown key", spec=("acceleration = [", "jerk = 1\nacceleration = [")),
    ),
    Case(
        "nan-acceleration-limit",
        robot("limits.acceleration", spec=("acceleration = [50.0,", "acceleration = [nan,")),
    ),
    Case(
        "unknown-ee-link",
        robot("ee_link: unknown link 'hand'", spec=('ee_link = "ee_link"', 'ee_link = "hand"')),
    ),
    Case(
        "inverted-joint-limits",
        robot(
            "joint 'joint2' limit: lower",
            urdf=(JOINT2_LIMIT, 'lower="1.0" upper="-1.0" velocity="1.28"'),
        ),
    ),
    Case(
        "nan-joint-limit",
        robot(
            "joint 'joint2' limit: lower",
            urdf=(JOINT2_LIMIT, 'lower="nan" upper="3.14159265359" velocity="1.28"'),
        ),
    ),
    Case(
        "zero-velocity-limit",
        robot("joint 'joint2' limit: velocity", urdf=('velocity="1.28"', 'velocity="0"')),
    ),
    Case(
        "missing-joint-limit",
        robot(
            "joint 'joint2' limit: missing",
            urdf=(f"<limit {JOINT2_LIMIT} effort=" + '"100"/>', ""),
        ),
    ),
    Case(
        "zero-joint-axis",
        robot("joint 'joint1' axis", urdf=('<axis xyz="0 0 1"/>', '<axis xyz="0 0 0"/>')),
    ),
    Case("broken-urdf", robot("cannot parse URDF", urdf=("</robot>", ""))),
    Case(
        "not-utf8",
        raw("latin1.toml", HRC.replace("worker", "w\xf6rker").encode("latin-1"), "not UTF-8"),
    ),
    Case("binary", raw("binary.toml", b"\x00\xff\x00", "not UTF-8")),
    Case("folder", raw("folder.toml", None, "is a folder")),
    Case("no-such-file", args("run", "{tmp}/missing.toml", names=("no such scenario file",))),
    Case("unknown-scenario", args("run", "no_such_scenario", names=("unknown scenario",))),
    Case("serve-unknown-scenario", args("serve", "--scenario", "nope", names=("unknown scen",))),
    Case(
        "out-unwritable",
        args(
            "run",
            "two_link_hrc",
            "--out",
            "/proc/ellipsafe-out",
            names=("--out", "cannot write there"),
        ),
    ),
    Case(
        "bench-out-unwritable",
        args(
            "bench",
            "--quick",
            "--out",
            "/proc/ellipsafe-out",
            names=("--out", "cannot write there"),
        ),
    ),
    Case(
        "sweep-out-unwritable",
        args(
            "sweep",
            "two_link_hrc",
            "--seeds",
            "1",
            "--noise-sigma",
            "0.01",
            "--out",
            "/proc/ellipsafe-out",
            names=("--out", "cannot write there"),
        ),
    ),
]

# argparse prints its usage (several lines) before "error: argument ...". app/cli/ needs a
# parser whose error() prints one line to honour "one line" for bad arguments too.
ARGPARSE_CASES = [
    Case("steps-zero", args("run", "two_link_hrc", "--steps", "0", names=("--steps",))),
    Case("steps-negative", args("run", "two_link_hrc", "--steps", "-3", names=("--steps",))),
    Case("steps-text", args("run", "two_link_hrc", "--steps", "many", names=("--steps",))),
    Case("candidate-3", args("run", "two_link_hrc", "--candidate", "3", names=("--candidate",))),
    Case("lookahead-neg", args("run", "two_link_hrc", "--lookahead", "-1", names=("--lookahead",))),
    Case("formulation", args("run", "two_link_hrc", "--formulation", "lp", names=("--formul",))),
    Case("no-scenario", args("run", names=("scenario",))),
    Case("serve-port", args("serve", "--port", "70000", names=("--port",))),
    Case(
        "seeds-huge",
        args(
            "sweep",
            "two_link_hrc",
            "--seeds",
            "99999999999999999999",
            "--noise-sigma",
            "0.01",
            names=("--seeds", "at most"),
        ),
    ),
    Case(
        "sigma-huge",
        args("run", "two_link_hrc", "--noise-sigma", "1e300", names=("--noise-sigma", "at most")),
    ),
    Case(
        "sweep-sigma-huge",
        args(
            "sweep",
            "two_link_hrc",
            "--seeds",
            "1",
            "--noise-sigma",
            "0.01,2",
            names=("--noise-sigma", "at most"),
        ),
    ),
]
OUT_CASE = Case(
    "out-is-a-file",
    args("run", "two_link_hrc", "--steps", "1", "--out", "{tmp}/afile", names=("afile",)),
)


#: Cases run as a subprocess of ``python -m app.cli`` (the rest in this process).
SUBPROCESS = {
    "toml-syntax",
    "unknown-robot",
    "broken-urdf",
    "no-such-file",
    "serve-unknown-scenario",
    "steps-text",
    "serve-port",
    "seeds-huge",
    OUT_CASE.id,
}


def _prepare(case: Case, folder: Path) -> tuple[list[str], list[str]]:
    folder.mkdir()
    (folder / "afile").write_text("not a folder\n")
    return case.make(folder)


def _execute_here(case: Case, folder: Path) -> tuple[Result, list[str]]:
    """The command through :func:`app.cli.main.main` in this process, from ``folder``."""
    from app.cli.main import main

    argv, names = _prepare(case, folder)
    out, err = io.StringIO(), io.StringIO()
    here, root = Path.cwd(), os.environ.pop("ELLIPSAFE_ROOT", None)
    try:
        os.chdir(folder)  # nothing is written into the repository
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as exc:  # argparse's usage errors
                code = exc.code if isinstance(exc.code, int) else 1
    finally:
        os.chdir(here)
        if root is not None:
            os.environ["ELLIPSAFE_ROOT"] = root
    return Result(code, out.getvalue(), err.getvalue()), names


def _execute(case: Case, folder: Path) -> tuple[Result, list[str]]:
    argv, names = _prepare(case, folder)
    environment = {k: v for k, v in os.environ.items() if k != "ELLIPSAFE_ROOT"}
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", *argv],
        cwd=folder,  # nothing is written into the repository
        env=environment,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    return Result(proc.returncode, proc.stdout, proc.stderr), names


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Result, list[str]]]:
    """Every case: those of :data:`SUBPROCESS` four at a time (each a fresh interpreter importing
    numpy, cvxpy, …) while the others run here, one after the other."""
    base = tmp_path_factory.mktemp("cli")
    cases = [*FILE_CASES, *ARGPARSE_CASES, OUT_CASE]
    assert len({c.id for c in cases}) == len(cases)
    assert {c.id for c in cases} >= SUBPROCESS
    with ThreadPoolExecutor(max_workers=4) as pool:
        futures = {c.id: pool.submit(_execute, c, base / c.id) for c in cases if c.id in SUBPROCESS}
        found = {c.id: _execute_here(c, base / c.id) for c in cases if c.id not in SUBPROCESS}
        return {**found, **{k: f.result() for k, f in futures.items()}}


def _check_one_line(result: Result, names: list[str]) -> None:
    text = f"exit {result.returncode}\nstdout:\n{result.stdout}\nstderr:\n{result.stderr}"
    assert "Traceback" not in result.stderr, text
    assert result.returncode == 2, text
    assert len(result.lines) == 1, text
    for name in names:
        assert name in result.lines[0], f"{name!r} not named:\n{text}"


@pytest.mark.parametrize("case", FILE_CASES, ids=lambda c: c.id)
def test_bad_file_or_name_gives_one_line_and_exit_2(results, case: Case) -> None:
    result, names = results[case.id]
    _check_one_line(result, names)
    assert result.lines[0].startswith("ellipsafe: error: ")
    assert not result.stdout.strip()  # nothing ran


@pytest.mark.parametrize("case", ARGPARSE_CASES, ids=lambda c: c.id)
def test_bad_argument_names_it_and_exits_2(results, case: Case) -> None:
    result, names = results[case.id]
    assert "Traceback" not in result.stderr, result.stderr
    assert result.returncode == 2, result.stderr
    last = result.lines[-1]
    assert "error: argument" in last or "required" in last, result.stderr
    for name in names:
        assert name in last, result.stderr


@pytest.mark.parametrize("case", ARGPARSE_CASES, ids=lambda c: c.id)
def test_bad_argument_gives_one_line(results, case: Case) -> None:
    result, names = results[case.id]
    _check_one_line(result, names)


def test_out_that_is_a_file_gives_one_line(results) -> None:
    result, names = results[OUT_CASE.id]
    _check_one_line(result, names)


def test_a_scenario_may_name_a_robot_spec_relative_to_itself(tmp_path: Path) -> None:
    """The robot cases above rely on it: a good copy of the robot loads from the copy."""
    from planner.scenario.loader import load_scenario

    make = robot()
    make(tmp_path)
    good = tmp_path / "robot" / "two_link.toml"
    scn = load_scenario(tmp_path / "bad.toml")
    assert scn.robot.urdf_path == good.parent / "two_link.urdf"
    assert scn.robot.name == "two_link"


def test_run_realtime_logs_deadline_hits(tmp_path: Path) -> None:
    """``run --realtime`` plans with the T_c·Δt deadline; every replan records ``deadline_hit``."""
    import json

    from app.cli.main import main

    out = tmp_path / "rt"
    assert main(["run", "two_link_rrc", "--formulation", "qp", "--steps", "5", "--realtime",
                 "--out", str(out)]) == 0  # fmt: skip
    replans = json.loads((out / "log.json").read_text())["replans"]
    assert len(replans) == 5
    assert all(isinstance(r["deadline_hit"], bool) for r in replans)


def test_default_run_folder_keeps_runs_with_other_options_apart(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without ``--out`` a noisy (or cv, or real-time) run keeps the plain run's log."""
    import json

    from app.cli.main import main

    monkeypatch.chdir(tmp_path)
    plain = ["run", "two_link_hrc", "--steps", "3"]
    assert main(plain) == 0
    assert main([*plain, "--noise", "kf", "--noise-sigma", "0.01", "--seed", "4"]) == 0
    assert main([*plain, "--noise", "chance", "--estimator", "cv", "--realtime"]) == 0
    runs = tmp_path / "runs"
    assert sorted(p.name for p in runs.iterdir()) == [
        "two_link_hrc_qps_c1_steps3",
        "two_link_hrc_qps_c1_steps3_kf_sigma0.01_seed4",
        "two_link_hrc_qps_c2_steps3_cv_rt_chance_sigma0_seed0_alpha0.05",
    ]
    plain_log = json.loads((runs / "two_link_hrc_qps_c1_steps3" / "log.json").read_text())
    assert plain_log["noise"] == {"mode": "none", "sigma": 0.0}
    kf_run = runs / "two_link_hrc_qps_c1_steps3_kf_sigma0.01_seed4"
    noisy = json.loads((kf_run / "log.json").read_text())
    assert noisy["noise"]["mode"] == "kf" and noisy["noise"]["seed"] == 4


def test_json_outputs_are_strict_json(tmp_path: Path) -> None:
    """A non-finite number (an SI that overflowed) is written as null, not as the NaN token
    that JSON parsers refuse; finite values are written unchanged."""
    import json

    from app.output import dumps, write_json

    doc = {"max_si": float("nan"), "rows": [1.5, float("inf"), {"x": -float("inf")}], "n": 3}
    assert json.loads(dumps(doc)) == {"max_si": None, "rows": [1.5, None, {"x": None}], "n": 3}
    assert dumps({"a": [0.1, 2]}) == json.dumps({"a": [0.1, 2]})
    write_json(tmp_path / "s.json", doc, indent=2)
    json.loads((tmp_path / "s.json").read_text(), parse_constant=pytest.fail)


def test_building_the_parser_stays_light() -> None:
    """``ellipsafe --help`` and a bad argument answer at once: a sub-command imports the planner,
    viser, Dask and matplotlib only when it runs (the lazy imports in app/cli/)."""
    probe = (
        "import sys\n"
        "from app.cli.main import build_parser\n"
        "build_parser().parse_args(['run', 'two_link_hrc'])\n"
        "heavy = ('cvxpy', 'scipy', 'viser', 'dask', 'matplotlib', 'planner.simulation')\n"
        "heavy = [m for m in heavy if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
