"""The front door: ``character-rl SUBCOMMAND``. Only this module parses arguments."""

from __future__ import annotations

import argparse
import shlex
import sys
import warnings
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, Any, NoReturn, TextIO

from character_rl.cli_backend import LostWorkerError, add_backend_options, backend_options

if TYPE_CHECKING:
    from character_rl.analysis.accuracy import AccuracyResult
    from character_rl.analysis.behaviour import BehaviourResult
    from character_rl.analysis.figure7 import Figure7Result
    from character_rl.inference.estimator import EstimatorConfig
    from character_rl.inference.smoothing import SmootherConfig


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line, like every other error of the CLI."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


def integer_at_least(minimum: int) -> Callable[[str], int]:
    """An argparse type: an integer >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {value}")
        return value

    parse.__name__ = f"integer >= {minimum}"
    return parse


def version_text() -> str:
    """What ``character-rl --version`` prints: this package's version, SUMO's and torch's."""
    from importlib import metadata

    from character_rl import __version__
    from character_rl.sim.binaries import sumo_version

    return f"character-rl {__version__} (SUMO {sumo_version()}, torch {metadata.version('torch')})"


class _VersionAction(argparse.Action):
    """``--version``: print :func:`version_text` and exit; worked out only when asked (it runs ``sumo --version``)."""

    def __init__(self, option_strings: list[str], dest: str, help: str | None = None) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help=help)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> NoReturn:
        print(version_text())
        parser.exit()


seed_arg = integer_at_least(0)  # argparse type of a seed (numpy's seed sequences take no negative ones)
count_arg = integer_at_least(1)  # argparse type of a count (steps, episodes, processes)


def _train(args: argparse.Namespace) -> int:
    from character_rl.analysis.training_curve import plot_run_curve
    from character_rl.rl.train import run_train, train_config

    config = train_config(args.preset, args.config, args.out, args.resume, seed=args.seed, workers=args.workers)
    outcome = run_train(config, args.out, args.resume, args.command, args.config, **backend_options(args))
    plot_run_curve(args.out)
    print(f"run folder: {args.out}")
    if outcome.stop_signal is not None and not outcome.finished:
        return 128 + outcome.stop_signal  # the shell's exit code for a stop by that signal
    return 0


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the multi-character TD3 policy against SUMO traffic",
                       epilog="Ctrl-C (or SIGTERM) lets the running episode end, checkpoints and exits 130 (143), so "
                              "that --resume goes on exactly; a second Ctrl-C stops at once. Metrics: metrics.csv "
                              "in --out, and TensorBoard events in --out/tensorboard when TensorBoard is installed.")
    p.add_argument("--preset", default=None, help="quick (default, 12-50 min on 2 cores, by the host) or paper; "
                   "with --resume and no --preset, the run's own config.json (with --config's keys over it)")
    p.add_argument("--config", default=None,
                   help="a TOML file overriding the preset (on --resume, the run's config.json) key by key")
    p.add_argument("--out", required=True, help="run folder, e.g. runs/quick")
    p.add_argument("--seed", type=seed_arg, default=None,
                   help="overrides the config's seed (default: its own, 0 in the presets)")
    p.add_argument("--workers", type=integer_at_least(0), default=None,
                   help="SUMO worker processes (0 = in-process; default: the config's, 0 in the presets; 2 with ray)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.set_defaults(func=_train)


def _behaviour(args: argparse.Namespace) -> int:
    from character_rl.analysis.behaviour import BehaviourConfig, run_behaviour
    from character_rl.analysis.figure7 import FIGURE7_CONFIG, run_figure7, shipped_axis_policies
    from character_rl.rl.policy import Policy
    from character_rl.rl.policy_env import load_policy, policy_env_config

    given = options_given(args, "steps", "others")
    if args.values is not None:
        given["values"] = tuple(args.values)
    if args.seeds is not None:
        given["seeds"] = tuple(range(args.seeds))
    try:
        config = replace(FIGURE7_CONFIG, **given) if args.figure7 else BehaviourConfig(**given)
    except ValueError as exc:  # it names its field, and each of the fields set here is the flag of that name
        raise ValueError(f"--{exc}") from None
    policy = load_policy(args.policy, args.scenario)
    if args.figure7:
        if args.along is not None or args.scenario is not None or args.others is not None:
            raise ValueError("--figure7: sweeps each policy on its own axis and training scenario (the other two "
                             "weights at the policies' own value); leave out --along, --scenario and --others")
        axis = shipped_axis_policies() if args.policies is None else [Policy.load(p) for p in args.policies]
        _print_result(run_figure7(axis, policy, args.out, config, **backend_options(args)))
        return 0
    env = policy_env_config(policy, scenario=args.scenario)
    _print_result(run_behaviour(policy, env, config, args.along, args.out, **backend_options(args)))
    return 0


def options_given(args: argparse.Namespace, *names: str, **renamed: str) -> dict[str, Any]:
    """The options given on the command line, by the config field of the same name (``renamed``: field=option);
    an option left out (None) is left to the config's own default (--help names it; tests/test_pipeline.py checks
    that the two agree)."""
    fields = {**{name: name for name in names}, **renamed}
    return {field: getattr(args, option) for field, option in fields.items() if getattr(args, option) is not None}


def _print_result(result: BehaviourResult | AccuracyResult | Figure7Result) -> None:
    """A job's text, then the files it wrote."""
    print(result.text)
    print("wrote " + ", ".join(str(p) for p in result.files.values()))


def _rollout(args: argparse.Namespace) -> int:
    from character_rl.rl.policy_env import load_policy
    from character_rl.trajectories.rollout import RolloutSpec, run_rollout

    spec = RolloutSpec(**options_given(args, "episodes", "steps", "seed", noise_std="noise"),
                       characters_file=None if args.characters == "random" else args.characters)
    path = run_rollout(load_policy(args.policy, args.scenario), spec, args.out, scenario=args.scenario,
                       agents=args.agents)
    print(f"trajectories written to {path}")
    return 0


def _estimator_config(args: argparse.Namespace) -> EstimatorConfig:
    """The estimator settings given on the command line (the job itself gives the per-vehicle smoother's states
    their cap margin unless ``--cap-margin-std`` is given: ``auto_cap_margin``)."""
    from character_rl.inference.estimator import EstimatorConfig

    return EstimatorConfig(**options_given(args, *(name for name, _ in _ESTIMATOR_OPTIONS)))


def _infer(args: argparse.Namespace) -> int:
    from character_rl.inference.infer import InferConfig, run_infer
    from character_rl.rl.policy import Policy

    config = InferConfig(args.trajectories, args.out, args.net, args.target_velocity, _estimator_config(args),
                         _smoother_config(args), auto_cap_margin=args.cap_margin_std is None)
    result = run_infer(Policy.load(args.policy) if args.policy else None, config, **backend_options(args))
    print(f"characters of {len(result.table)} vehicle(s) written to {result.path}")
    return 0


def _smoother_config(args: argparse.Namespace) -> SmootherConfig | None:
    """The state smoother ``--smooth`` asks for: ``scene`` (also without the option) pools every vehicle's rows
    where the table names the neighbours, ``vehicle`` smooths each vehicle's own rows alone; None with
    ``--no-smooth``."""
    if args.smooth == _NO_SMOOTH:
        return None
    from character_rl.inference.smoothing import SmootherConfig

    return SmootherConfig(scene=args.smooth != "vehicle")


def _accuracy(args: argparse.Namespace) -> int:
    from character_rl.analysis.accuracy import AccuracyConfig, run_accuracy
    from character_rl.rl.policy_env import load_policy, policy_env_config

    policy = load_policy(args.policy, args.scenario)
    env = policy_env_config(policy, scenario=args.scenario)
    given = options_given(args, "episodes", "noise_episodes", "steps", "seed")
    if args.noise is not None:
        given["noise_levels"] = tuple(args.noise)
    config = AccuracyConfig(**given, estimator=_estimator_config(args), smoother=_smoother_config(args),
                            auto_cap_margin=args.cap_margin_std is None)
    _print_result(run_accuracy(policy, env, config, out=args.out, **backend_options(args)))
    return 0


_ESTIMATOR_OPTIONS: tuple[tuple[str, type], ...] = (
    ("lr", float), ("iterations", int), ("window", int), ("sigma", float), ("restarts", int), ("start_grid", int),
    ("cap_margin_std", float),
)


_ESTIMATOR_HELP = {  # the defaults named here are EstimatorConfig's (tests/test_pipeline.py checks them)
    "lr": "Adam's first step size, in scaled character units (C is [-1, 1] per component); it decays on plateaus "
          "(default 0.05; the paper: 1e-3)",
    "iterations": "at most this many Adam steps per restart; rows stop earlier once converged (default 1000)",
    "window": "samples N per vehicle: its last N, and a vehicle with fewer is an error (default: up to the paper's "
              "N = 3000 each, all of a shorter trajectory)",
    "sigma": "std of the observer model's acceleration noise, scaled acceleration units (default 0.3)",
    "restarts": "optimisations per vehicle; the best one is kept (default 4)",
    "start_grid": "restarts start from the best points of a grid of this many points per component over C; "
                  "0: uniform random starts (default 4, at most 10)",
    "cap_margin_std": "with smoothed states: how many state std below its estimate the safety cap may lie, so that "
                      "an acceleration near it counts as capped or free (default 0; 2 when the per-vehicle smoother "
                      "supplies the states: --smooth vehicle, or a table without nb_* columns)",
}


def _add_estimator_options(p: argparse.ArgumentParser) -> None:
    """The estimator's settings as ``--lr`` etc.; unset ones keep :class:`EstimatorConfig`'s defaults."""
    group = p.add_argument_group("estimator (docs/inference.md)")
    for name, tp in _ESTIMATOR_OPTIONS:
        group.add_argument(f"--{name.replace('_', '-')}", dest=name, type=tp, default=None, help=_ESTIMATOR_HELP[name])


def _add_policy_options(p: argparse.ArgumentParser, scenario: bool) -> None:
    """``--policy`` (and, for commands that drive, ``--scenario``), defaulting to the shipped ones."""
    p.add_argument("--policy", default=None, help="policy file (default: the shipped policy of the scenario's world, "
                                                  "the ring's or the roundabout's)")
    if scenario:
        p.add_argument("--scenario", default=None, help="scenario folder, or 'ring' / 'roundabout' for the shipped "
                                                         "ones (default: the policy's)")


def _add_policy_commands(sub: argparse._SubParsersAction) -> None:
    b = sub.add_parser("behaviour", help="behaviour against character (the paper's Figure 7)")
    _add_policy_options(b, scenario=True)
    # Options left out (default None) take their config's default, which the help texts name (checked by
    # tests/test_pipeline.py; importing the configs to format them would cost seconds on every start).
    b.add_argument("--values", type=float, nargs="+", default=None,
                   help="values of c_k to sweep, at least 5 (default 0 1/3 2/3 1 4/3 5/3 2)")
    b.add_argument("--seeds", type=count_arg, default=None, help="seeds per value, at least 3 (default 3)")
    b.add_argument("--steps", type=count_arg, default=None,
                   help="steps per run, more than the 300 warm-up steps left out of the measures (default 3000)")
    b.add_argument("--along", type=float, nargs=3, default=None, metavar=("D1", "D2", "D3"),
                   help="sweep c = value * (D1, D2, D3) instead of each axis (a ray through C)")
    b.add_argument("--others", type=float, default=None,
                   help="the other two weights while one is swept (default: 0 for a policy of all of C, Figure 7's "
                        "edge; an axis policy's own held value); a positive value probes the trade-off inside C")
    b.add_argument("--figure7", action="store_true",
                   help="Figure 7 as a reward ablation: the three axis policies (shipped, or --policies), each on its "
                        "own axis, beside --policy's axis sweep; 10 seeds unless --seeds")
    b.add_argument("--policies", nargs=3, default=None, metavar=("C1", "C2", "C3"),
                   help="with --figure7: the policies trained on the axes C_1, C_2, C_3 (default: the shipped ones)")
    b.add_argument("--out", required=True, help="output folder")
    b.set_defaults(func=_behaviour)

    r = sub.add_parser("rollout", help="drive a scenario with a policy and record every vehicle's trajectory")
    _add_policy_options(r, scenario=True)
    r.add_argument("--characters", default="random", help="CSV vehicle_id,c1,c2,c3,v_target, or 'random'")
    r.add_argument("--agents", type=count_arg, default=None,
                   help="learning agents with random characters (default 21, the paper's |E|, beside the policy's "
                        "SUMO cars; not with a characters file)")
    r.add_argument("--episodes", type=count_arg, default=None,
                   help="episodes to drive, each with new characters (default 1)")
    r.add_argument("--steps", type=count_arg, default=None, help="steps of 0.1 s per episode (default 3000)")
    r.add_argument("--noise", type=float, default=None,
                   help="std of Gaussian noise on the scaled observations (default 0)")
    r.add_argument("--seed", type=seed_arg, default=None, help="seed of placement, characters and noise (default 0)")
    r.add_argument("--out", required=True, help="trajectory file (.parquet or .csv)")
    r.set_defaults(func=_rollout)

    i = sub.add_parser("infer", help="estimate every vehicle's character from its trajectory; write a CSV")
    _add_policy_options(i, scenario=False)
    i.add_argument("--trajectories", required=True, help="a file, folder or glob: .parquet/.csv tables, SUMO FCD .xml")
    i.add_argument("--net", default=None, help="the .net.xml of the FCD's run (FCD input only): a ring's, or a "
                                               "roundabout's in its scenario folder")
    i.add_argument("--target-velocity", type=float, default=None,
                   help="v* assumed for every FCD vehicle, m/s (FCD input only; default: the policy's training v*, "
                        "3.5 for the shipped policy)")
    _add_estimator_options(i)
    _add_smooth_option(i, "estimate the states first (the default), which noisy observations need: 'scene' (the "
                          "default) pools all vehicles' rows where the table names the neighbours, 'vehicle' uses "
                          "each vehicle's own rows alone (a Kalman/RTS smoother)")
    i.add_argument("--out", required=True, help="output CSV, e.g. characters.csv")
    i.set_defaults(func=_infer)

    a = sub.add_parser("accuracy", help="inference accuracy: contours, estimated vs true, table vs noise (Fig. 8)")
    _add_policy_options(a, scenario=True)
    a.add_argument("--episodes", type=count_arg, default=None, help="episodes with random characters (default 10)")
    a.add_argument("--noise-episodes", type=count_arg, default=None,
                   help="of those, how many enter the noise table (default 3, at most --episodes)")
    a.add_argument("--steps", type=count_arg, default=None,
                   help="steps per episode (default 3000: the paper's N = 3000 samples per agent)")
    a.add_argument("--noise", type=float, nargs="+", default=None,
                   help="observation-noise std levels, scaled units (default 0 0.01 0.05 0.1 0.2 0.3)")
    a.add_argument("--seed", type=seed_arg, default=None,
                   help="seed of the episodes' placement, characters and noise (default 0)")
    _add_smooth_option(a, "every noise level on estimated states, as infer does (the default: 'scene')")
    _add_estimator_options(a)
    a.add_argument("--out", required=True, help="output folder")
    a.set_defaults(func=_accuracy)


_NO_SMOOTH = "off"  # args.smooth after --no-smooth (None: neither option given, which smooths as 'scene')


def _add_smooth_option(parser: argparse.ArgumentParser, text: str) -> None:
    """``--smooth [scene|vehicle]`` and ``--no-smooth`` into ``args.smooth`` (read by :func:`_smoother_config`)."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--smooth", nargs="?", const="scene", default=None, choices=("scene", "vehicle"), help=text)
    group.add_argument("--no-smooth", dest="smooth", action="store_const", const=_NO_SMOOTH, default=None,
                       help="use the observations as they are (exact ones lose nothing by smoothing, noisy ones lose "
                            "much without it: docs/inference.md)")


def _eft(args: argparse.Namespace) -> int:
    from character_rl.eft.config import EftConfig
    from character_rl.eft.protocol import ProtocolConfig, run_protocol
    from character_rl.rl.policy_env import load_policy, policy_env_config
    policy = load_policy(args.policy, args.scenario)
    lists: dict[str, Any] = {name: tuple(values) for name, values in options_given(args, "groups", "modes").items()}
    config = ProtocolConfig(**options_given(args, "runs", "steps", "seed"), **lists,
                            eft=EftConfig(**options_given(args, "horizon", "window", "every")))
    result = run_protocol(policy, policy_env_config(policy, scenario=args.scenario), config, args.out)
    print(result.text + "wrote " + ", ".join(str(p) for p in result.files.values()))
    return 0


def _add_eft(sub: argparse._SubParsersAction) -> None:  # the defaults named: ProtocolConfig's, EftConfig's
    p = sub.add_parser("eft", help="episodic future thinking: the paper's protocol (Table 2), each mode against none")
    _add_policy_options(p, scenario=True)
    p.add_argument("--groups", type=count_arg, nargs="+", default=None, help="numbers n of groups (default 1 2 3 4 5)")
    p.add_argument("--modes", nargs="+", default=None, help="of none oracle inferred fce (default: all four)")
    p.add_argument("--runs", type=count_arg, default=None, help="runs per n, new characters each (default 10)")
    p.add_argument("--steps", type=count_arg, default=None, help="steps T per episode (default 3000)")
    p.add_argument("--seed", type=seed_arg, default=None, help="seed of the characters and SUMO seeds (default 0)")
    p.add_argument("--horizon", type=count_arg, default=None, help="steps of D foreseen (default 1)")
    p.add_argument("--window", type=count_arg, default=None, help="inferred: pairs per vehicle (default 3000)")
    p.add_argument("--every", type=count_arg, default=None, help="inferred: steps between estimates (default 100)")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_eft)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser."""
    parser = Parser(
        prog="character-rl",
        description="Learning drivers with characters c = (c1, c2, c3) in SUMO traffic: build scenarios, train one "
                    "multi-character TD3 policy, drive with it, and infer every vehicle's character from its "
                    "trajectory. 'character-rl demo' runs the whole pipeline on the shipped defaults.")
    parser.add_argument("--version", action=_VersionAction, help="print the versions of character-rl, SUMO and torch")
    sub = parser.add_subparsers(dest="subcommand", required=True)
    from character_rl.cli_world import add_world_commands  # here: it takes this module's argument types

    add_world_commands(sub)
    _add_train(sub)
    _add_policy_commands(sub)
    _add_eft(sub)
    add_backend_options(sub)
    return parser


def _show_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: TextIO | None = None, line: str | None = None) -> None:
    """A warning as one line for a command's user, ``warning: message`` on stderr (no source file and line)."""
    print(f"warning: {message}", file=sys.stderr if file is None else file)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one subcommand; bad input (a bad value, a missing or unreadable file) prints one line
    ``error: ...`` and returns 2; a worker lost under the command (``LostWorkerError``) the same, returning 1."""
    args = build_parser().parse_args(argv)
    name = args.subcommand
    args.command = shlex.join(["character-rl", *(sys.argv[1:] if argv is None else argv)])
    try:
        with warnings.catch_warnings():  # restores the warnings machinery on the way out
            warnings.showwarning = _show_warning
            return int(args.func(args))
    except (ValueError, OSError, LostWorkerError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1 if isinstance(exc, LostWorkerError) else 2
    except KeyboardInterrupt:
        resumable = {"behaviour": "the finished runs are kept", "accuracy": "the finished episodes are kept",
                     "infer": "the estimated episodes are kept", "eft": "the finished episodes are kept"}
        hint = f"; {resumable[name]}: run the same command again to go on" if name in resumable else ""
        print(f"interrupted{hint}", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
