"""The ``ellipsafe`` command line: ``run`` (headless), ``serve`` (browser demo) and more.

Bad input (a file, an argument) prints one line naming what is wrong and exits with code 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from app.noise_cli import nonnegative_int, positive_int
from app.output import add_prediction_argument
from planner.exceptions import EllipsafeError

EXIT_USAGE = 2


class _OneLineParser(argparse.ArgumentParser):
    """argparse with one line on bad arguments (no usage dump), exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run a scenario headless and write log.json / summary.json")
    p.add_argument("scenario", help="scenario name (static_scenarios/) or path to a .toml file")
    p.add_argument(
        "--formulation",
        choices=("qp", "qps", "nlp"),
        default="qps",
        help="QP (section 4.4.3), QPS (section 4.6) or the NLP (4.10) (default qps)",
    )
    p.add_argument(
        "--candidate",
        type=int,
        choices=(1, 2),
        default=None,
        help="safety-index candidate (3.14) or (3.16) (default: the scenario's params.candidate)",
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help="run exactly this many steps (default: until the goal or the scenario's max_steps)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output folder (default runs/<scenario>_<formulation>_c<candidate>, with the "
        "options that differ from the defaults appended; see README)",
    )
    p.add_argument("--plots", action="store_true", help="also write path/SI/jerk PNG figures")
    p.add_argument(
        "--estimator",
        choices=("ca", "cv2", "cv"),
        default="ca",
        help="agent prediction: ca = constant acceleration (default), cv2 = constant velocity "
        "from a lag-free difference, cv = the dissertation's (4.1)",
    )
    p.add_argument(
        "--realtime",
        action="store_true",
        help="end every replan within T_c*dt, as a real controller must (results then depend "
        "on this machine's speed); default: no deadline, repeatable",
    )
    p.add_argument(
        "--lookahead",
        type=nonnegative_int,
        default=None,
        metavar="STEPS",
        help="control steps past the horizon that the soft look-ahead rows check (default: the "
        "scenario's params.lookahead_steps; 0: the dissertation's horizon only)",
    )
    from app.noise_cli import add_noise_arguments

    add_prediction_argument(p, note="; with noise, set takes --noise kf")
    add_noise_arguments(p)
    p.set_defaults(func=cmd_run)


def default_run_folder(
    name: str, args: argparse.Namespace, candidate: int, noise: dict | None
) -> Path:
    """runs/<scenario>_<formulation>_c<candidate>, then one part per option off its default.

    So that a run with ``--steps``, ``--estimator``, ``--realtime``, ``--lookahead`` or noise
    does not overwrite the plain run's log: e.g. ``runs/two_link_hrc_qps_c1_kf_sigma0.005_seed3``.
    """
    from planner.noise import CHANCE_MODES

    parts = [name, args.formulation, f"c{candidate}"]
    if args.steps is not None:
        parts.append(f"steps{args.steps}")
    if args.estimator != "ca":
        parts.append(args.estimator)
    if args.prediction != "point":
        parts.append(args.prediction)
    if args.realtime:
        parts.append("rt")
    if args.lookahead is not None:
        parts.append(f"lookahead{args.lookahead}")
    if noise is not None:
        parts += [noise["mode"], f"sigma{noise['sigma']:g}", f"seed{noise['seed']}"]
        if noise["mode"] in CHANCE_MODES:
            parts.append(f"alpha{noise['alpha']:g}")
    return Path("runs") / "_".join(parts)


def cmd_run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from app.output import writable_folder
    from app.report import log_document, write_run
    from planner.scenario import load_scenario
    from planner.simulation import RunOptions, summarize

    scenario = load_scenario(args.scenario)
    options = RunOptions(
        formulation=args.formulation,
        candidate=args.candidate,
        stop_at_goal=args.steps is None,
        estimator=args.estimator,
        realtime=args.realtime,
        lookahead=args.lookahead,
        prediction=args.prediction,
    )
    from app.noise_cli import make_simulation, noise_settings

    noise = noise_settings(args, scenario)  # None without --noise / --noise-sigma
    sim = make_simulation(scenario, options, noise)
    out = args.out or default_run_folder(scenario.name, args, sim.config.safety.candidate, noise)
    writable_folder(out)  # before the run, not after it
    total = args.steps or scenario.max_steps
    with tqdm(total=total, desc=f"{scenario.name} {args.formulation}", unit="step") as bar:
        sim.run(total, progress=lambda _k: bar.update(1))
    doc = log_document(sim, noise=noise)
    write_run(out, doc)
    if args.plots:
        from app.plots import write_plots

        write_plots(doc, out)
    s = summarize(sim.log, scenario.dt, sim.config.safety.S_a)
    reached = f"goal at step {s['steps_to_goal']}" if s["reached_goal"] else "goal NOT reached"
    if s.get("status") == "stuck":
        reached += f" (stuck from step {s['stuck_step']}: nothing blocks it)"
    if s.get("joint_goal_step") is not None:
        reached += f", joint-space attraction from step {s['joint_goal_step']}"
    print(
        f"{scenario.name} {args.formulation.upper()} c{sim.config.safety.candidate}: {reached}, "
        f"max SI {s['max_si']:.4f}, max |jerk| {s['max_abs_jerk']:.0f} rad/s³, replan median "
        f"{1e3 * s['replan_time_median_s']:.2f} ms (p99 {1e3 * s['replan_time_p99_s']:.2f} ms), "
        f"fallbacks {s['fallbacks']}, SI > S_a: {s['silent_violations']} silent / "
        f"{s['agent_caused_violations']} agent-caused steps → {out}"
    )
    errors = [r["status"] for r in sim.log.replans if str(r["status"]).startswith("error")]
    if errors:  # the loop braked and went on; say why (log.json has every one)
        print(f"{len(errors)} replan(s) failed in the planner, e.g. {errors[0]}", file=sys.stderr)
    return 0


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number within 0..65535, got {value}")
    return value


def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="browser demo: the live planner on a viser server")
    p.add_argument(
        "--scenario", default="two_link_hrc", help="scenario to start with (default two_link_hrc)"
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1; 0.0.0.0 for every interface)",
    )
    p.add_argument("--port", type=_port, default=8080, help="port (default 8080; 0: any free port)")
    p.add_argument(
        "--no-loop",
        dest="loop",
        action="store_false",
        help="do not start the run again after the goal (the Loop checkbox starts off)",
    )
    add_prediction_argument(p, note="; the Prediction dropdown switches it")
    p.set_defaults(func=cmd_serve)


def cmd_serve(args: argparse.Namespace) -> int:
    from app.server import serve
    from planner.scenario import load_scenario

    load_scenario(args.scenario)  # a bad name fails here, with one line
    _check_bind(args.host, args.port)  # viser would retry other ports forever
    serve(args.scenario, host=args.host, port=args.port, loop=args.loop, prediction=args.prediction)
    return 0


def _check_bind(host: str, port: int) -> None:
    """Fail with one line when the address cannot be listened on."""
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        family, kind, proto, _, address = infos[0]
        with socket.socket(family, kind, proto) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.bind(address)
    except OSError as exc:
        raise EllipsafeError(f"--host {host} --port {port}: cannot listen there ({exc})") from None


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineParser(
        prog="ellipsafe",
        description="Online collision-free trajectory generation in ellipsoid coordinates.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _add_run(sub)
    _add_serve(sub)
    from app import bench
    from app.noise_cli import register_sweep

    bench.register(sub)
    register_sweep(sub)
    from app import fit_cli

    fit_cli.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except EllipsafeError as exc:
        print(f"ellipsafe: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # e.g. the disk filled up while writing the results
        print(f"ellipsafe: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
