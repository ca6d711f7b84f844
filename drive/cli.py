"""The `drive` command: one subcommand per pipeline stage.

Examples:
    drive collect --scenario highway-fast --expert rule --episodes 200 --seed 0 \\
        --out datasets/highway-fast-rule --workers 2
    drive collect --scenario highway-fast --expert pursuit --action continuous --episodes 100 \\
        --out datasets/highway-fast-pursuit
    drive collect --scenario highway-fast --expert rule --episodes 400 --out datasets/highway-fast-rule --resume
    drive collect --scenario highway --expert rule --target-speeds 10,15,20,25,30 --out datasets/highway-slow-ok
    drive dataset info datasets/highway-fast-rule
    drive train bc --dataset datasets/highway-fast-rule --out policies/highway-fast-bc
    drive train bc --dataset datasets/highway-fast-pursuit --for sac --out policies/highway-fast-cont-bc
    drive train bc --dataset datasets/highway-fast-pursuit --for td3 --out policies/highway-fast-td3-bc
    drive train bc --dataset datasets/highway-fast-image-rule --teacher policies/highway-fast-dagger \\
        --out policies/highway-fast-image-distilled
    drive train dagger --scenario highway-fast --expert rule --init policies/highway-fast-bc --rounds 5 \\
        --episodes-per-round 50 --beta linear --out policies/highway-fast-dagger
    drive finetune ppo --init policies/highway-fast-bc --scenario highway-fast --timesteps 100000 \\
        --out policies/highway-fast-ppo-ft
    drive finetune sac --init policies/highway-fast-cont-bc --scenario highway-fast --action continuous \\
        --timesteps 100000 --out policies/highway-fast-sac-ft
    drive finetune ppo --init none --timesteps 100000 --out policies/highway-fast-ppo-scratch
    drive finetune dqn --demo-dataset datasets/highway-fast-rule --timesteps 100000 \\
        --out policies/highway-fast-dqfd
    drive finetune td3 --init policies/highway-fast-td3-bc --demo-dataset datasets/highway-fast-pursuit \\
        --action continuous --timesteps 100000 --out policies/highway-fast-td3-bc-ft
    drive pipeline --config configs/quick.toml
    drive pipeline --config configs/full.toml --run-dir runs/full
    drive eval --policy rule --policy policies/highway-fast-bc --scenario highway-fast
    drive eval --policy policies/highway-fast-dagger --episodes 200 --videos 0 --out reports/dagger-quick \\
        --fail-above collision_rate=0.05
    drive report compare reports/highway-fast reports/highway-fast-ppo --out reports/merged
    drive watch --policy policies/highway-fast-dagger --scenario highway-fast --episodes 3
    drive watch --policy rule --first-seed 17 --episodes 1 --out videos/rule-seed-17
    python -m drive --help
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import gc
import inspect
import json
import logging
import sys
import textwrap
import types
import typing
from pathlib import Path
from typing import Any

from drive.envs import CAMERA_DEFAULTS, META_ACTIONS, ActionKind, ObservationKind, ScenarioConfig

logger = logging.getLogger("drive")


@functools.cache
def _field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings of a dataclass (the string literal under each field), for --help texts."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    docs: dict[str, str] = {}
    body = tree.body[0].body  # type: ignore[attr-defined]
    for node, following in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            if isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant):
                # argparse %-formats help texts: a literal "1%" must reach it as "1%%".
                docs[node.target.id] = " ".join(str(following.value.value).split()).replace("%", "%%")
    return docs


@functools.cache
def _type_hints(config: type) -> dict[str, Any]:
    return typing.get_type_hints(config)


def _option(
    parser: Any, flag: str, config: Any, name: str, *, default_text: str | None = None, **kwargs: Any
) -> None:
    """An option for the field `name` of the config dataclass `config`: its help is the field's docstring, its
    default the dataclass default, its choices a Literal type's values, its type the annotation's.

    `default_text` replaces the "(default: ...)" note where the default is decided at run time.
    """
    field = config.__dataclass_fields__[name]
    hint = _type_hints(config)[name]
    options = (
        [a for a in typing.get_args(hint) if a is not type(None)]
        if typing.get_origin(hint) in (types.UnionType, typing.Union)
        else [hint]
    )
    kind = options[0]
    if hint is bool:
        kwargs.setdefault("action", "store_true")
    elif typing.get_origin(kind) is typing.Literal:
        kwargs.setdefault("choices", typing.get_args(kind))
    elif kind in (int, float):
        kwargs.setdefault("type", kind)
    if (
        "default" not in kwargs
        and field.default is not dataclasses.MISSING
        and not isinstance(field.default, Path)
    ):
        kwargs["default"] = field.default
    help_text = _field_docs(config)[name]
    if default_text is not None:
        help_text += f" (default: {default_text})"
    elif kwargs.get("default") not in (None, False):
        help_text += " (default: %(default)s)"
    parser.add_argument(flag, help=help_text, **kwargs)


def _examples(command: str) -> str | None:
    """The lines of this module's examples that run `drive COMMAND`, for that command's --help."""
    examples = __doc__.split("Examples:")[1] if __doc__ else ""
    runs: list[str] = []
    for line in examples.splitlines():
        if line.startswith("        ") and runs:  # the continuation of a long command
            runs[-1] += line + "\n"
        elif line.strip():
            runs.append(line + "\n")
    chosen = [run for run in runs if run.startswith(f"    drive {command} ")]
    return "examples:\n" + "".join(chosen) if chosen else None


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors that point at --help instead of dumping the usage, and no prefix
    matching: `--episode 1` is an error, not `--episodes 1`."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        command = str(kwargs.get("prog", "")).removeprefix("drive").strip()
        if command and "epilog" not in kwargs:  # a subcommand: its examples under its options
            kwargs["epilog"] = _examples(command)
            kwargs["formatter_class"] = argparse.RawDescriptionHelpFormatter
        super().__init__(*args, **kwargs)

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _add_scenario_options(parser: argparse.ArgumentParser, on_policy: bool = True) -> None:
    """The scenario's options; `on_policy`: the command acts on a policy, whose observation and camera it uses."""
    group = parser.add_argument_group("scenario")
    _option(group, "--scenario", ScenarioConfig, "name", dest="scenario")
    _option(
        group,
        "--observation",
        ScenarioConfig,
        "observation",
        default=None,
        default_text="the policy's, else kinematics",
    )
    _option(
        group,
        "--action",
        ScenarioConfig,
        "action",
        default=None,
        default_text="the expert's or policy's kind, else discrete",
    )
    _option(group, "--observed-vehicles", ScenarioConfig, "observed_vehicles")
    _option(group, "--vehicles", ScenarioConfig, "vehicles_count", dest="vehicles_count")
    _option(group, "--density", ScenarioConfig, "vehicles_density", dest="vehicles_density")
    _option(group, "--lanes", ScenarioConfig, "lanes_count", dest="lanes_count")
    _option(group, "--duration", ScenarioConfig, "duration_s", dest="duration_s")
    _option(group, "--policy-frequency", ScenarioConfig, "policy_frequency_hz", dest="policy_frequency_hz")
    _option(
        group,
        "--simulation-frequency",
        ScenarioConfig,
        "simulation_frequency_hz",
        dest="simulation_frequency_hz",
    )
    _option(
        group,
        "--target-speeds",
        ScenarioConfig,
        "target_speeds_mps",
        dest="target_speeds_mps",
        type=str,
        metavar="M/S,M/S,...",
        default_text="highway-env's 20,25,30; comma-separated, e.g. 10,15,20,25,30",
    )
    camera = "the policy's, else %s" if on_policy else "%s"
    _option(
        group,
        "--image-size",
        ScenarioConfig,
        "image_size_px",
        dest="image_size_px",
        type=str,
        metavar="WxH",
        default=None,
        default_text=camera % "x".join(map(str, CAMERA_DEFAULTS["image_size_px"])),
    )
    for flag, name in (
        ("--image-px-per-m", "image_px_per_m"),
        ("--image-ego-x", "image_ego_x"),
        ("--image-stack", "image_stack"),
    ):
        _option(
            group,
            flag,
            ScenarioConfig,
            name,
            dest=name,
            default=None,
            default_text=camera % CAMERA_DEFAULTS[name],
        )
    _option(group, "--sim", ScenarioConfig, "sim")


def _add_engine_options(parser: argparse.ArgumentParser) -> None:
    from drive.collect import CollectConfig

    group = parser.add_argument_group("where episodes run")
    _option(group, "--backend", CollectConfig, "backend")
    _option(group, "--ray-address", CollectConfig, "ray_address")


def _numbers(flag: str, text: str | None) -> tuple[float, ...] | None:
    """A comma-separated list of numbers given to `flag` (None where it was not given)."""
    if text is None:
        return None
    try:
        return tuple(float(part) for part in text.split(","))
    except ValueError:
        raise ValueError(f"{flag} {text!r} is not a comma-separated list of numbers") from None


def _trained_settings_from_args(
    args: argparse.Namespace, policies: tuple[str, ...], observation: str
) -> dict[str, Any]:
    """The decision rate, set-points and image settings given; those left unset are the policies' own (the first
    policy's decision settings, on images the first image policy's camera), or the defaults."""
    from drive.policies import policy_settings

    settings = policy_settings(list(policies), observation)
    if args.target_speeds_mps:
        settings["target_speeds_mps"] = _numbers("--target-speeds", args.target_speeds_mps)
    if args.policy_frequency_hz is not None:
        settings["policy_frequency_hz"] = args.policy_frequency_hz
    if args.image_size_px:
        width, _, height = args.image_size_px.partition("x")
        if not (width.isdigit() and height.isdigit()):
            raise ValueError(
                f"--image-size {args.image_size_px!r} is not WIDTHxHEIGHT in pixels, e.g. 192x64"
            )
        settings["image_size_px"] = (int(width), int(height))
    for name in ("image_px_per_m", "image_ego_x", "image_stack"):
        if getattr(args, name) is not None:
            settings[name] = getattr(args, name)
    return settings


def _scenario_from_args(
    args: argparse.Namespace,
    default_action: ActionKind = "discrete",
    default_observation: ObservationKind = "kinematics",
    drivers: tuple[str, ...] = (),
    policies: tuple[str, ...] = (),
) -> ScenarioConfig:
    """The scenario the options name; `drivers` (experts or policy paths) who read highway-env's simulator
    get the exact core when the user left the core to drive; decision and image settings left unset are those
    of `policies` (`_trained_settings_from_args`)."""
    observation = args.observation or default_observation
    return ScenarioConfig(
        name=args.scenario,
        observation=observation,
        action=args.action or default_action,
        observed_vehicles=args.observed_vehicles,
        vehicles_count=args.vehicles_count,
        vehicles_density=args.vehicles_density,
        lanes_count=args.lanes_count,
        duration_s=args.duration_s,
        simulation_frequency_hz=args.simulation_frequency_hz,
        sim="fast" if args.sim == "auto" and _reads_simulator(drivers) else args.sim,
        **_trained_settings_from_args(args, policies, observation),
    )


def _reads_simulator(drivers: tuple[str, ...]) -> bool:
    from drive.experts import EXPERTS

    return any(EXPERTS[name].privileged for name in drivers if name in EXPERTS)


def _cmd_collect(args: argparse.Namespace) -> int:
    from drive.collect import CollectConfig, collect
    from drive.experts import EXPERTS

    expert_actions: tuple[ActionKind, ...] = (
        EXPERTS[args.expert].actions if args.expert in EXPERTS else ("discrete",)
    )
    config = CollectConfig(
        scenario=_scenario_from_args(args, expert_actions[0], drivers=(args.expert,)),
        expert=args.expert,
        n_episodes=args.episodes,
        seed=args.seed,
        action_noise=args.action_noise,
        noise_actions=tuple(args.noise_actions.split(",")) if args.noise_actions else None,
        out=Path(args.out) if args.out else Path("datasets") / f"{args.scenario}-{args.expert}",
        n_workers=args.workers,
        n_envs=args.envs,
        backend=args.backend,
        ray_address=args.ray_address,
        resume=args.resume,
        overwrite=args.overwrite,
        commit_every=args.commit_every,
        progress=not args.no_progress,
    )
    result = collect(config)
    print(
        f"{result.path}: added {result.n_added} episodes ({result.n_frames_added} frames) in {result.seconds:.1f} s; "
        f"{result.n_episodes} episodes in total"
    )
    return 0


def _cmd_dataset_info(args: argparse.Namespace) -> int:
    from drive.dataset import summarize

    summary = summarize(Path(args.path))
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"dataset     {args.path}")
    disturbed = (
        f", executed actions disturbed by noise {summary['action_noise']:g}"
        + (f" (drawn from {','.join(summary['noise_actions'])})" if summary["noise_actions"] else "")
        if summary["action_noise"]
        else ""
    )
    print(f"expert      {summary['expert']} on {summary['scenario']}{disturbed}")
    print(f"episodes    {summary['episodes']}")
    print(f"frames      {summary['frames']}")
    print(
        f"return      {summary['return_mean']:.2f} ± {summary['return_std']:.2f} (min {summary['return_min']:.2f}, max {summary['return_max']:.2f})"
    )
    print(f"collisions  {summary['collisions']} ({100 * summary['collision_rate']:.1f}% of episodes)")
    print(f"speed       {summary['mean_speed_mps']:.2f} m/s mean")
    if "action_histogram" in summary:
        names = META_ACTIONS
        total = max(sum(summary["action_histogram"]), 1)
        print(
            "actions     "
            + ", ".join(
                f"{names[i] if i < len(names) else i}: {c} ({100 * c / total:.0f}%)"
                for i, c in enumerate(summary["action_histogram"])
            )
        )
    else:
        print(
            f"actions     min {summary['action_min']}, max {summary['action_max']}, mean {summary['action_mean']}"
        )
    return 0


def _add_fit_options(parser: argparse.ArgumentParser, class_balance: float | None = None) -> None:
    from drive.bc import FitConfig

    group = parser.add_argument_group("fitting")
    _option(group, "--epochs", FitConfig, "n_epochs", dest="epochs")
    _option(group, "--batch-size", FitConfig, "batch_size")
    _option(group, "--lr", FitConfig, "learning_rate", dest="lr")
    _option(group, "--ent-weight", FitConfig, "ent_weight")
    _option(group, "--l2-weight", FitConfig, "l2_weight")
    if class_balance is None:
        _option(group, "--class-balance", FitConfig, "class_balance")
    else:
        _option(group, "--class-balance", FitConfig, "class_balance", default=class_balance)
    group.add_argument(
        "--no-prior-correction",
        action="store_true",
        help="with class balance, let the balanced loss lean the policy's decisions towards rare actions",
    )
    _option(group, "--start-weight", FitConfig, "start_weight")
    _option(group, "--start-decisions", FitConfig, "start_decisions")
    _option(group, "--val-fraction", FitConfig, "val_fraction")
    _option(group, "--patience", FitConfig, "patience")
    _option(group, "--lr-drops", FitConfig, "lr_drops")
    group.add_argument("--no-augment", action="store_true", help="turn off image augmentation")
    _option(group, "--affordance-weight", FitConfig, "affordance_weight")
    _option(group, "--seed", FitConfig, "seed")


def _fit_from_args(args: argparse.Namespace):
    from drive.bc import FitConfig

    return FitConfig(
        n_epochs=args.epochs,
        batch_size=args.batch_size,
        learning_rate=args.lr,
        ent_weight=args.ent_weight,
        l2_weight=args.l2_weight,
        class_balance=args.class_balance,
        prior_correction=not args.no_prior_correction,
        start_weight=args.start_weight,
        start_decisions=args.start_decisions,
        val_fraction=args.val_fraction,
        patience=args.patience,
        lr_drops=args.lr_drops,
        augment=not args.no_augment,
        affordance_weight=args.affordance_weight,
        seed=args.seed,
    )


def _cmd_train_bc(args: argparse.Namespace) -> int:
    from drive.bc import BCConfig, train_bc

    config = BCConfig(
        dataset=Path(args.dataset),
        out=Path(args.out),
        algorithm=args.algorithm,
        network=args.network,
        teacher=Path(args.teacher) if args.teacher else None,
        ensemble=args.ensemble,
        fit=_fit_from_args(args),
        overwrite=args.overwrite,
        resume=args.resume,
        device=args.device,
        progress=not args.no_progress,
    )
    result = train_bc(config)
    fit = result.fit
    quality = (
        f"val accuracy {fit.val_accuracy:.3f}"
        if fit.val_accuracy is not None
        else f"val action MSE {fit.val_action_mse:.4f}"
    )
    print(
        f"{result.out}: {fit.epochs} epochs (best {fit.best_epoch}), val loss {fit.best_val_loss:.4f}, {quality}, "
        f"{fit.samples_per_s:.0f} samples/s, {fit.seconds:.0f} s"
    )
    return 0


def _cmd_train_dagger(args: argparse.Namespace) -> int:
    from drive.dagger import DAggerConfig, run_dagger
    from drive.policies import policy_kinds

    action, observation = policy_kinds([args.init])
    config = DAggerConfig(
        scenario=_scenario_from_args(
            args, action, observation, drivers=(args.expert,), policies=(args.init,)
        ),
        expert=args.expert,
        init=Path(args.init),
        dataset=Path(args.dataset) if args.dataset else None,
        out=Path(args.out),
        n_rounds=args.rounds,
        n_episodes_per_round=args.episodes_per_round,
        beta=args.beta,
        beta_value=args.beta_value,
        n_eval_episodes=args.eval_episodes,
        critical_weight=args.critical_weight,
        critical_horizon=args.critical_horizon,
        escape_labels=args.escape_labels,
        fit=_fit_from_args(args),
        n_workers=args.workers,
        n_envs=args.envs,
        backend=args.backend,
        ray_address=args.ray_address,
        overwrite=args.overwrite,
        device=args.device,
        progress=not args.no_progress,
    )
    result = run_dagger(config)
    for row in result.rounds:
        print(
            f"round {row['round']}: beta {row['beta']:.2f}, {row['dataset_episodes']} episodes, collisions "
            f"{100 * row['collision_rate']:.1f}% [{100 * row['collision_rate_ci_low']:.1f}, {100 * row['collision_rate_ci_high']:.1f}], "
            f"return {row['return_mean']:.2f}, score {row['score']:.3f}"
        )
    print(f"{result.out}: final policy (model.zip, model_card.json), rounds.csv, dataset/")
    return 0


def _cmd_finetune(args: argparse.Namespace) -> int:
    from drive.finetune import FinetuneConfig, finetune
    from drive.policies import ALGORITHMS, policy_kinds

    if args.init is None and not (args.demo_dataset and ALGORITHMS[args.algorithm].dqfd):
        raise ValueError(
            "--init is required: a pretrained policy folder, or none to train from scratch "
            "(DQN with --demo-dataset may leave it out: DQfD from the demonstrations alone)"
        )
    init = None if args.init in (None, "none") else Path(args.init)
    action, observation = policy_kinds([args.init] if init else [], algorithm=args.algorithm)
    config = FinetuneConfig(
        algorithm=args.algorithm,
        scenario=_scenario_from_args(
            args,
            default_action=action,
            default_observation=observation,
            policies=(args.init,) if init else (),
        ),
        init=init,
        out=Path(args.out),
        total_timesteps=args.timesteps,
        n_envs=args.envs,
        seed=args.seed,
        network=args.network,
        learning_rate=args.lr,
        gamma=args.gamma,
        reward=args.reward,
        collision_penalty=args.collision_penalty,
        ttc_penalty=args.ttc_penalty,
        crash_replay=args.crash_replay,
        crash_rewind=args.crash_rewind,
        train_densities=_numbers("--train-densities", args.train_densities),
        critic_warmup_steps=args.critic_warmup,
        pretrain_steps=args.pretrain_steps,
        pretrain_learning_rate=args.pretrain_lr,
        exploration=args.exploration,
        kl_weight=args.kl_weight,
        kl_decay_steps=args.kl_decay_steps,
        kl_weight_final=args.kl_weight_final,
        demo_dataset=Path(args.demo_dataset) if args.demo_dataset else None,
        demo_ratio=args.demo_ratio,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        utd_ratio=args.utd_ratio,
        critic_layer_norm=args.critic_layer_norm,
        eval_every=args.eval_every,
        n_eval_episodes=args.eval_episodes,
        confirm_episodes=args.confirm_episodes,
        n_eval_workers=args.eval_workers,
        eval_density=args.eval_density,
        best_by=args.best_by,
        overwrite=args.overwrite,
        device=args.device,
        progress=not args.no_progress,
    )
    result = finetune(config)
    tables = [(config.n_eval_episodes, result.curve)]
    if result.confirmed:
        tables.append((config.confirm_episodes, result.confirmed))
    for episodes, rows in tables:
        print(f"on {episodes} validation episodes:")
        for row in rows:
            kept = "  (kept)" if row == result.best else ""
            print(
                f"step {row['step']:>7}: return {row['return_mean']:.2f} [{row['return_mean_ci_low']:.2f}, "
                f"{row['return_mean_ci_high']:.2f}], collisions {100 * row['collision_rate']:.1f}%, "
                f"score {row['score']:.3f}{kept}"
            )
    files = "curve.csv, confirmed.csv" if result.confirmed else "curve.csv"
    print(f"{result.out}: best model (model.zip, model_card.json), {files}, checkpoints/, logs/")
    return 0


def _cmd_pipeline(args: argparse.Namespace) -> int:
    from drive.pipeline import VERDICT_FILE, PipelineConfig, run_pipeline
    from drive.runs import read_json

    config = PipelineConfig.from_toml(Path(args.config))
    report = run_pipeline(config, Path(args.run_dir) if args.run_dir else None, progress=not args.no_progress)
    summary = read_json(report / "summary.json")
    print(f"{'policy':>16}  {'collisions':>20}  {'return':>7}  {'score':>6}  {'autonomy':>8}")
    for label, values in summary["policies"].items():
        low, high = values["collision_rate_ci"]
        print(
            f"{label:>16}  {100 * values['collision_rate']:5.1f}% [{100 * low:4.1f}, {100 * high:5.1f}]  "
            f"{values['return_mean']:7.2f}  {values['score']:6.3f}  {values['autonomy_pct']:7.1f}%"
        )
    print(f"report: {report / 'report.html'} (summary.md, summary.json)")
    print()
    print((report.parent / VERDICT_FILE).read_text(), end="")
    return 0


def _metric_bounds(items: list[str], flag: str) -> dict[str, float]:
    bounds = {}
    for item in items:
        metric, _, value = item.partition("=")
        try:
            bounds[metric] = float(value)
        except ValueError:
            raise ValueError(
                f"{flag} {item!r} is not METRIC=NUMBER, e.g. {flag} collision_rate=0.05"
            ) from None
    return bounds


def _cmd_eval(args: argparse.Namespace) -> int:
    from drive.evaluate import EvalConfig, evaluate
    from drive.policies import policy_kinds

    action, observation = policy_kinds(args.policy)
    config = EvalConfig(
        scenario=_scenario_from_args(
            args, action, observation, drivers=tuple(args.policy), policies=tuple(args.policy)
        ),
        policies=tuple(args.policy),
        n_episodes=args.episodes,
        first_seed=args.first_seed,
        out=Path(args.out) if args.out else Path("reports") / args.scenario,
        n_workers=args.workers,
        n_envs=args.envs,
        bucket_by=tuple(args.bucket_by or ()),
        backend=args.backend,
        ray_address=args.ray_address,
        autonomy_mode=args.autonomy_mode,
        n_videos=args.videos,
        overwrite=args.overwrite,
        fail_below=_metric_bounds(args.fail_below, "--fail-below"),
        fail_above=_metric_bounds(args.fail_above, "--fail-above"),
        device=args.device,
        progress=not args.no_progress,
    )
    result = evaluate(config)
    for label, values in result.summary["policies"].items():
        print(
            f"{label:>24}: collisions {100 * values['collision_rate']:.1f}% "
            f"[{100 * values['collision_rate_ci'][0]:.1f}, {100 * values['collision_rate_ci'][1]:.1f}], "
            f"return {values['return_mean']:.2f}, score {values['score']:.3f}, speed {values['mean_speed_mps']:.1f} m/s, "
            f"autonomy {values['autonomy_pct']:.1f}%"
        )
    videos = ", videos/" if config.n_videos else ""
    print(f"report: {result.out / 'report.html'} (summary.json, summary.md, episodes.csv/.parquet{videos})")
    failures = result.summary["gates"]["failed"]
    for failure in failures:
        print(f"gate failed: {failure}", file=sys.stderr)
    return 3 if failures else 0


def _cmd_watch(args: argparse.Namespace) -> int:
    import os

    from drive.evaluate import watch
    from drive.policies import PolicySource, policy_kinds
    from drive.seeding import scenario_seeds

    if args.episodes < 1:
        raise ValueError(f"--episodes {args.episodes}: watch at least 1")
    action, observation = policy_kinds([args.policy])
    scenario = _scenario_from_args(args, action, observation, drivers=(args.policy,), policies=(args.policy,))
    # Rendering runs on the exact core, whose episodes the batched core's equal.
    scenario = scenario.replace(sim="fast") if scenario.sim != "fast" else scenario
    source = PolicySource(args.policy)
    source.validate(scenario)
    display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    out = Path(args.out) if args.out else Path("videos") / source.label
    seeds = scenario_seeds("eval", args.first_seed, args.episodes)
    for episode, path in watch(
        scenario,
        args.policy,
        seeds,
        out,
        window=display and not args.no_window,
        device=args.device,
        overwrite=args.overwrite,
    ):
        print(
            f"{path}: seed {episode.seed}, {len(episode)} steps, return {episode.episode_return:.2f}"
            f"{', collision' if episode.crashed else ''}"
        )
    return 0


def _cmd_report_compare(args: argparse.Namespace) -> int:
    from drive.report import compare_reports

    out = Path(args.out)
    summary = compare_reports(
        [Path(p) for p in args.reports], out, overwrite=args.overwrite, bucket_by=tuple(args.bucket_by or ())
    )
    print(
        f"{out / 'report.html'}: {len(summary['policies'])} policies on seeds {summary['seeds'][0]}-{summary['seeds'][1]}"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    from drive.collect import CollectConfig
    from drive.evaluate import EvalConfig

    parser = _Parser(
        prog="drive",
        description="Imitation-then-RL driving on highway-env.",
        epilog=__doc__.split("Examples:")[1] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    collect = commands.add_parser("collect", help="record an expert's demonstrations as a LeRobot dataset")
    _option(collect, "--expert", CollectConfig, "expert")
    _option(collect, "--episodes", CollectConfig, "n_episodes", dest="episodes")
    _option(collect, "--seed", CollectConfig, "seed")
    _option(collect, "--action-noise", CollectConfig, "action_noise")
    _option(collect, "--noise-actions", CollectConfig, "noise_actions", metavar="NAME,NAME,...", type=str)
    _option(collect, "--out", CollectConfig, "out", default_text="datasets/SCENARIO-EXPERT")
    _option(collect, "--workers", CollectConfig, "n_workers", dest="workers")
    _option(collect, "--envs", CollectConfig, "n_envs", dest="envs")
    _option(collect, "--resume", CollectConfig, "resume")
    _option(collect, "--overwrite", CollectConfig, "overwrite")
    _option(collect, "--commit-every", CollectConfig, "commit_every")
    collect.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    _add_scenario_options(collect, on_policy=False)
    _add_engine_options(collect)
    collect.set_defaults(func=_cmd_collect)

    from drive.bc import BCConfig

    train = commands.add_parser("train", help="train policies by imitation: bc, dagger")
    train_commands = train.add_subparsers(dest="train_command", required=True, metavar="METHOD")
    bc = train_commands.add_parser("bc", help="behavioural cloning of a dataset into an SB3 policy")
    _option(bc, "--dataset", BCConfig, "dataset", required=True)
    _option(bc, "--out", BCConfig, "out", required=True)
    _option(bc, "--for", BCConfig, "algorithm", dest="algorithm")
    _option(bc, "--network", BCConfig, "network")
    _option(bc, "--teacher", BCConfig, "teacher", metavar="POLICY", type=str)
    _option(bc, "--ensemble", BCConfig, "ensemble", metavar="K", default_text="5 on kinematics, 1 on images")
    _option(bc, "--overwrite", BCConfig, "overwrite")
    _option(bc, "--resume", BCConfig, "resume")
    _option(bc, "--device", BCConfig, "device")
    bc.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    _add_fit_options(bc)
    bc.set_defaults(func=_cmd_train_bc)

    from drive.dagger import CLASS_BALANCE, DAggerConfig

    dagger = train_commands.add_parser(
        "dagger", help="DAgger: the learner drives, the expert labels, retrain each round"
    )
    _option(dagger, "--expert", DAggerConfig, "expert")
    _option(dagger, "--init", DAggerConfig, "init", required=True)
    _option(dagger, "--dataset", DAggerConfig, "dataset")
    _option(dagger, "--out", DAggerConfig, "out", required=True)
    _option(dagger, "--rounds", DAggerConfig, "n_rounds", dest="rounds")
    _option(dagger, "--episodes-per-round", DAggerConfig, "n_episodes_per_round", dest="episodes_per_round")
    _option(dagger, "--beta", DAggerConfig, "beta")
    _option(dagger, "--beta-value", DAggerConfig, "beta_value")
    _option(dagger, "--eval-episodes", DAggerConfig, "n_eval_episodes", dest="eval_episodes")
    _option(dagger, "--critical-weight", DAggerConfig, "critical_weight")
    _option(dagger, "--critical-horizon", DAggerConfig, "critical_horizon")
    _option(dagger, "--escape-labels", DAggerConfig, "escape_labels")
    _option(dagger, "--workers", DAggerConfig, "n_workers", dest="workers")
    _option(dagger, "--envs", DAggerConfig, "n_envs", dest="envs")
    _option(dagger, "--overwrite", DAggerConfig, "overwrite")
    _option(dagger, "--device", DAggerConfig, "device")
    dagger.add_argument("--no-progress", action="store_true", help="hide progress bars")
    _add_fit_options(dagger, class_balance=CLASS_BALANCE)
    _add_scenario_options(dagger)
    _add_engine_options(dagger)
    dagger.set_defaults(func=_cmd_train_dagger)

    from drive.finetune import FinetuneConfig

    ft = commands.add_parser(
        "finetune", help="fine-tune a pretrained policy with PPO, SAC, DQN or TD3 (or train from scratch)"
    )
    _option(ft, "algorithm", FinetuneConfig, "algorithm", default=None, default_text="none, name one")
    _option(
        ft, "--init", FinetuneConfig, "init", default=None,
        default_text="required; none to train from scratch; DQN with --demo-dataset may leave it out, for DQfD",
    )  # fmt: skip
    _option(ft, "--out", FinetuneConfig, "out", required=True)
    _option(ft, "--timesteps", FinetuneConfig, "total_timesteps", dest="timesteps")
    _option(ft, "--envs", FinetuneConfig, "n_envs", dest="envs")
    _option(ft, "--seed", FinetuneConfig, "seed")
    _option(ft, "--network", FinetuneConfig, "network")
    _option(ft, "--lr", FinetuneConfig, "learning_rate", dest="lr")
    _option(ft, "--gamma", FinetuneConfig, "gamma")
    _option(ft, "--reward", FinetuneConfig, "reward")
    _option(ft, "--collision-penalty", FinetuneConfig, "collision_penalty")
    _option(ft, "--ttc-penalty", FinetuneConfig, "ttc_penalty")
    _option(ft, "--crash-replay", FinetuneConfig, "crash_replay")
    _option(ft, "--crash-rewind", FinetuneConfig, "crash_rewind")
    _option(ft, "--critic-warmup", FinetuneConfig, "critic_warmup_steps", dest="critic_warmup")
    _option(ft, "--pretrain-steps", FinetuneConfig, "pretrain_steps")
    _option(ft, "--pretrain-lr", FinetuneConfig, "pretrain_learning_rate", dest="pretrain_lr")
    _option(ft, "--exploration", FinetuneConfig, "exploration")
    _option(ft, "--kl-weight", FinetuneConfig, "kl_weight", dest="kl_weight")
    ft.add_argument(
        "--bc-weight",
        dest="kl_weight",
        type=float,
        default=argparse.SUPPRESS,
        help="the same as --kl-weight, under the name that fits the regulariser of SAC, DQN and TD3",
    )
    _option(ft, "--kl-decay-steps", FinetuneConfig, "kl_decay_steps")
    _option(ft, "--kl-weight-final", FinetuneConfig, "kl_weight_final")
    _option(ft, "--demo-dataset", FinetuneConfig, "demo_dataset")
    _option(ft, "--demo-ratio", FinetuneConfig, "demo_ratio")
    _option(ft, "--n-steps", FinetuneConfig, "n_steps")
    _option(ft, "--batch-size", FinetuneConfig, "batch_size")
    _option(ft, "--utd-ratio", FinetuneConfig, "utd_ratio")
    _option(ft, "--critic-layer-norm", FinetuneConfig, "critic_layer_norm")
    _option(ft, "--eval-every", FinetuneConfig, "eval_every")
    _option(ft, "--eval-episodes", FinetuneConfig, "n_eval_episodes", dest="eval_episodes")
    _option(ft, "--confirm-episodes", FinetuneConfig, "confirm_episodes")
    _option(ft, "--eval-workers", FinetuneConfig, "n_eval_workers", dest="eval_workers")
    _option(
        ft,
        "--train-densities",
        FinetuneConfig,
        "train_densities",
        type=str,
        metavar="D,D,...",
        default_text="the scenario's --density; comma-separated, e.g. 1,1.75",
    )
    _option(ft, "--eval-density", FinetuneConfig, "eval_density")
    _option(ft, "--best-by", FinetuneConfig, "best_by")
    _option(ft, "--overwrite", FinetuneConfig, "overwrite")
    _option(ft, "--device", FinetuneConfig, "device")
    ft.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    _add_scenario_options(ft)
    ft.set_defaults(func=_cmd_finetune)

    evaluation = commands.add_parser(
        "eval", help="safety and comfort of policies on held-out seeds, as a report"
    )
    _option(
        evaluation,
        "--policy",
        EvalConfig,
        "policies",
        dest="policy",
        action="append",
        required=True,
        default=None,
        default_text="none; repeat for several",
    )
    _option(evaluation, "--episodes", EvalConfig, "n_episodes", dest="episodes")
    _option(evaluation, "--first-seed", EvalConfig, "first_seed")
    _option(evaluation, "--out", EvalConfig, "out", default_text="reports/SCENARIO")
    _option(evaluation, "--workers", EvalConfig, "n_workers", dest="workers")
    _option(evaluation, "--envs", EvalConfig, "n_envs", dest="envs")
    evaluation.add_argument(
        "--bucket-by",
        action="append",
        metavar="LABEL",
        help="a policy whose crashes make a difficulty bucket (repeat; default: the first policy)",
    )
    _option(evaluation, "--autonomy-mode", EvalConfig, "autonomy_mode")
    _option(evaluation, "--videos", EvalConfig, "n_videos", dest="videos")
    evaluation.add_argument(
        "--fail-below",
        action="append",
        default=[],
        metavar="METRIC=VALUE",
        help="exit with status 3 when any policy's METRIC (a summary.json key) is below VALUE",
    )
    evaluation.add_argument(
        "--fail-above",
        action="append",
        default=[],
        metavar="METRIC=VALUE",
        help="exit with status 3 when any policy's METRIC is above VALUE, e.g. collision_rate=0.05",
    )
    _option(evaluation, "--overwrite", EvalConfig, "overwrite")
    _option(evaluation, "--device", EvalConfig, "device")
    evaluation.add_argument("--no-progress", action="store_true", help="hide progress bars")
    _add_scenario_options(evaluation)
    _add_engine_options(evaluation)
    evaluation.set_defaults(func=_cmd_eval)

    watching = commands.add_parser(
        "watch", help="drive a policy on a few held-out seeds and render each episode to MP4 (and a window)"
    )
    watching.add_argument(
        "--policy", required=True, help="an expert name, a drive policy folder or an SB3 zip (LABEL=PATH)"
    )
    watching.add_argument("--episodes", type=int, default=3, help="episodes to watch (default: %(default)s)")
    watching.add_argument(
        "--first-seed",
        type=int,
        default=0,
        help="offset of the first seed in the held-out range, as drive eval counts it (default: %(default)s)",
    )
    watching.add_argument("--out", help="folder for the MP4s (default: videos/LABEL)")
    watching.add_argument("--overwrite", action="store_true", help="replace videos already in --out")
    watching.add_argument(
        "--no-window", action="store_true", help="write the MP4s only, even where a display exists"
    )
    _option(watching, "--device", EvalConfig, "device")
    _add_scenario_options(watching)
    watching.set_defaults(func=_cmd_watch)

    pipeline = commands.add_parser(
        "pipeline", help="collect, BC, DAgger, fine-tuning, baselines and the report, cached"
    )
    pipeline.add_argument(
        "--config", required=True, help="pipeline TOML, e.g. configs/quick.toml or configs/full.toml"
    )
    pipeline.add_argument("--run-dir", help="run directory (default: runs/NAME from the config)")
    pipeline.add_argument("--no-progress", action="store_true", help="hide progress bars")
    pipeline.set_defaults(func=_cmd_pipeline)

    report = commands.add_parser("report", help="work with evaluation reports")
    report_commands = report.add_subparsers(dest="report_command", required=True, metavar="ACTION")
    compare = report_commands.add_parser("compare", help="merge reports on the same seeds into one")
    compare.add_argument("reports", nargs="+", help="report folders written by drive eval")
    compare.add_argument("--out", required=True, help="folder for the merged report")
    compare.add_argument("--overwrite", action="store_true", help="replace an existing report at --out")
    compare.add_argument(
        "--bucket-by",
        action="append",
        metavar="LABEL",
        help="a policy whose crashes make a difficulty bucket (repeat; default: the first policy)",
    )
    compare.set_defaults(func=_cmd_report_compare)

    dataset = commands.add_parser("dataset", help="inspect datasets")
    dataset_commands = dataset.add_subparsers(dest="dataset_command", required=True, metavar="ACTION")
    info = dataset_commands.add_parser(
        "info", help="episodes, frames, actions, returns and collisions of a dataset"
    )
    info.add_argument("path", help="dataset directory")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    info.set_defaults(func=_cmd_dataset_info)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    from tqdm.contrib.logging import logging_redirect_tqdm

    from drive.dataset import DatasetError

    try:
        with logging_redirect_tqdm():  # log lines above the progress bar, not through it
            return int(args.func(args) or 0)
    except (ValueError, DatasetError, FloatingPointError) as error:
        print(f"drive {args.command}: error: {error}", file=sys.stderr)
        return 2
    except OSError as error:  # a path the commands did not check themselves: say which, and why
        if error.filename and error.strerror:
            message = f"{error.filename}: {error.strerror}: check the path and its permissions"
        else:
            message = str(error)
        print(f"drive {args.command}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if hasattr(args, "resume"):
            kept = "committed work is kept (resume with --resume)"
        elif args.command in ("train", "finetune", "eval", "pipeline"):
            kept = "committed work is kept (the same command resumes it)"
        elif args.command == "watch":
            kept = "the videos written so far are kept"
        else:
            kept = "nothing was changed"
        print(f"drive {args.command}: interrupted; {kept}", file=sys.stderr)
        return 130
    finally:
        # Free pyarrow's readers while Arrow is alive: left to the interpreter's teardown, their threads can
        # abort the process ("terminate called without an active exception", apache/arrow#34314).
        gc.collect()


if __name__ == "__main__":
    raise SystemExit(main())
