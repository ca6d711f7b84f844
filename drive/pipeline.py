"""`drive pipeline`: demonstrations to a safety report in one command, with stages cached by content.

collect -> BC -> DAgger -> PPO fine-tuning, the continuous track (pursuit -> BC -> SAC fine-tuning), the
value-based family where enabled (BC of DQN's Q network -> DQfD; BC of TD3's actor -> TD3+BC), the
from-scratch baselines, then `drive eval` of every policy on the same held-out seeds and one comparison
report. Each stage's output folder records a key (a hash of its settings and of its inputs' keys): a rerun
skips every stage whose key matches, or whose record lacks only settings that are at their defaults now (they
did not exist when it ran; `drive.bc.FIT_BEFORE_RECORDED` names the one whose old behaviour is not its default),
and a killed run resumes inside the first unfinished stage.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import shutil
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import drive
from drive.envs import ScenarioConfig
from drive.experts import expert_settings
from drive.policies import ALGORITHMS, Algorithm
from drive.runs import (
    FolderLock,
    RunError,
    copy_tree,
    identity,
    provenance,
    read_json,
    with_defaults,
    write_json,
    write_text,
)

logger = logging.getLogger(__name__)

STAGE_FILE = "stage.json"
# The value-based algorithms' sections, and the track each learns on: the same demonstrations as PPO (discrete)
# or SAC (continuous), with a BC stage of its own network.
VALUE_BASED_TRACKS: dict[Algorithm, str] = {"dqn": "discrete", "td3": "continuous"}
# Each learned policy is judged against its track's expert, the policy it started from, and its rival family's.
RIVALS = {"dqn-finetuned": "ppo-finetuned", "td3-finetuned": "sac-finetuned"}
HEADLINE_FILE = "headline.md"
VERDICT_FILE = "verdict.txt"


@dataclass(frozen=True)
class PipelineConfig:
    """The whole recipe, read from a TOML file (see configs/quick.toml and configs/full.toml)."""

    name: str
    scenario: dict[str, Any]
    seed: int = 0
    workers: int = 2
    collect: dict[str, Any] = field(default_factory=dict)
    bc: dict[str, Any] = field(default_factory=dict)
    dagger: dict[str, Any] = field(default_factory=dict)
    ppo: dict[str, Any] = field(default_factory=dict)
    continuous: dict[str, Any] = field(default_factory=dict)
    sac: dict[str, Any] = field(default_factory=dict)
    dqn: dict[str, Any] = field(default_factory=dict)
    td3: dict[str, Any] = field(default_factory=dict)
    scratch: dict[str, Any] = field(default_factory=dict)
    eval: dict[str, Any] = field(default_factory=dict)
    source: Path | None = None

    @classmethod
    def from_toml(cls, path: Path) -> PipelineConfig:
        if Path(path).is_dir():
            raise ValueError(
                f"{path} is a folder, not a pipeline config: pass a TOML file such as configs/quick.toml"
            )
        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise FileNotFoundError(
                f"no pipeline config at {path}: see configs/ for quick.toml and full.toml"
            ) from None
        except UnicodeDecodeError:
            raise ValueError(
                f"{path} is not a text file: pass a TOML file such as configs/quick.toml"
            ) from None
        except tomllib.TOMLDecodeError as error:
            raise ValueError(f"{path} is not valid TOML ({error})") from None
        known = {f for f in cls.__dataclass_fields__ if f != "source"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(
                f"{path}: unknown section or key {', '.join(unknown)} (known: {', '.join(sorted(known))})"
            )
        if "name" not in data or "scenario" not in data:
            raise ValueError(f"{path} needs a name and a [scenario] table")
        if not isinstance(data["scenario"], dict):
            raise ValueError(f"{path}: scenario must be a table, [scenario], not a value")
        unknown = sorted(set(data["scenario"]) - set(ScenarioConfig.__dataclass_fields__))
        if unknown:
            raise ValueError(f"{path}: unknown key {', '.join(unknown)} in [scenario]")
        _check_types(data, path)
        ScenarioConfig(**data["scenario"])  # validates the scenario now, with its own message
        for section, allowed in _section_keys().items():
            if not isinstance(data.get(section, {}), dict):
                raise ValueError(f"{path}: {section} must be a table, [{section}], not a value")
            unknown = sorted(set(data.get(section, {})) - allowed)
            if unknown:
                raise ValueError(
                    f"{path}: unknown key {', '.join(unknown)} in [{section}] (known: {', '.join(sorted(allowed))})"
                )
        config = cls(**data, source=Path(path))
        try:
            config.stage_configs()  # every stage's own range checks, before anything is written
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from None
        return config

    def bc_fit(self) -> dict[str, Any]:
        """[bc]'s fitting keys (FitConfig's), which DAgger's refits share: all but `ensemble`, the discrete BC's
        own."""
        return {k: v for k, v in self.bc.items() if k != "ensemble"}

    def collection(self, section: str) -> dict[str, Any]:
        """CollectConfig's keywords from [collect] or [continuous]; the continuous track records as many
        episodes as [collect] unless it says otherwise."""
        keys = getattr(self, section)
        noise_actions = keys.get("noise_actions")
        return {
            "expert": keys.get("expert", "rule" if section == "collect" else "pursuit"),
            "n_episodes": keys.get("episodes", self.collect.get("episodes")),
            "action_noise": keys.get("action_noise", 0.0),
            "noise_actions": None if noise_actions is None else tuple(noise_actions),
        }

    def dagger_settings(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """[dagger]'s own keys, and the fitting keys (FitConfig's) that override [bc]'s for DAgger's refits:
        an aggregate ten times BC's dataset fits at a larger batch in the same time."""
        from drive.bc import FitConfig

        own = {k: v for k, v in self.dagger.items() if k not in FitConfig.__dataclass_fields__}
        return own, {k: v for k, v in self.dagger.items() if k not in own}

    def stage_configs(self) -> list[Any]:
        """The configs of every stage, with placeholder paths: building them runs their checks."""
        from drive.bc import BCConfig, FitConfig
        from drive.collect import CollectConfig
        from drive.dagger import CLASS_BALANCE, DAggerConfig
        from drive.evaluate import EvalConfig
        from drive.finetune import FinetuneConfig

        scenario = ScenarioConfig(**self.scenario)
        continuous = scenario.replace(action="continuous")
        teacher = self.collection("collect")["expert"]
        if "episodes" not in self.collect:
            raise ValueError("[collect] needs episodes, the number of demonstrations to record")
        ppo = {k: v for k, v in self.ppo.items() if k != "init"}
        if self.ppo.get("init", "dagger") not in ("bc", "dagger"):
            raise ValueError(
                f'[ppo] init = {self.ppo["init"]!r}: use "bc" or "dagger", the policy PPO starts from'
            )
        here = Path(".")
        dagger, dagger_fit = self.dagger_settings()
        configs = [
            CollectConfig(
                scenario=scenario, seed=self.seed, n_workers=self.workers, **self.collection("collect")
            ),
            BCConfig(
                dataset=here,
                out=here,
                ensemble=self.bc.get("ensemble"),
                fit=FitConfig(seed=self.seed, **self.bc_fit()),
            ),
            DAggerConfig(
                scenario=scenario,
                expert=teacher,
                init=here,
                out=here,
                fit=FitConfig(
                    seed=self.seed, **{"class_balance": CLASS_BALANCE, **self.bc_fit(), **dagger_fit}
                ),
                n_workers=self.workers,
                **dagger,
            ),
            FinetuneConfig(algorithm="ppo", scenario=scenario, init=here, out=here, seed=self.seed, **ppo),
            EvalConfig(scenario=scenario, n_workers=self.workers, **self.eval),
        ]
        if self.continuous.get("enabled", True):
            configs += [
                CollectConfig(scenario=continuous, **self.collection("continuous")),
                FinetuneConfig(
                    algorithm="sac", scenario=continuous, init=here, out=here, seed=self.seed, **self.sac
                ),
            ]
        for algorithm, track in VALUE_BASED_TRACKS.items():
            section = self.value_based(algorithm)
            if section is not None:
                on = scenario if track == "discrete" else continuous
                configs.append(
                    FinetuneConfig(
                        algorithm=algorithm, scenario=on, init=here, out=here, seed=self.seed, **section
                    )
                )
        return configs

    def value_based(self, algorithm: Algorithm) -> dict[str, Any] | None:
        """The fine-tuning settings of an enabled [dqn] or [td3] section, None where it is off. TD3 learns on
        the continuous track's demonstrations, so it needs that track."""
        section = dict(getattr(self, algorithm))
        if not section.pop("enabled", False):
            return None
        if VALUE_BASED_TRACKS[algorithm] == "continuous" and not self.continuous.get("enabled", True):
            raise ValueError(
                f"[{algorithm}] learns from the continuous track's demonstrations: enable [continuous]"
            )
        return section

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "source"}


# Fields that say where a stage reads and writes, or how fast it runs, not what it produces: paths under the
# run folder are covered by the inputs' keys.
_NOT_SETTINGS = (
    "out",
    "init",
    "dataset",
    "demo_dataset",
    "n_workers",
    "n_eval_workers",
    "backend",
    "ray_address",
    "resume",
    "overwrite",
    "commit_every",
    "reference_cache",
    "progress",
    "device",
    "fail_below",
    "fail_above",
)


def _settings(config: Any) -> dict[str, Any]:
    """Every field of a stage's config that shapes its result, defaults included, so a changed default reruns it."""
    settings = identity(config, tuple(f for f in _NOT_SETTINGS if f in config.__dataclass_fields__))
    # Not on the simulation core, whose results are identical.
    settings.get("scenario", {}).pop("sim", None)
    return settings


def _canonical(data: dict[str, Any]) -> dict[str, Any]:
    """`data` as its JSON record reads back, so settings compare equal to those a stage recorded."""
    return json.loads(json.dumps(data, sort_keys=True, default=str))


def _section_keys() -> dict[str, set[str]]:
    """The keys each section may set: its stage config's fields, less those the pipeline sets itself."""
    from drive.bc import FitConfig
    from drive.dagger import DAggerConfig
    from drive.evaluate import EvalConfig
    from drive.finetune import FinetuneConfig

    fields = lambda config, *set_here: set(config.__dataclass_fields__) - set(set_here)
    tuning = fields(
        FinetuneConfig,
        "algorithm",
        "scenario",
        "init",
        "out",
        "seed",
        "n_eval_workers",
        "overwrite",
        "progress",
    )
    return {
        "collect": {"expert", "episodes", "action_noise", "noise_actions"},
        "bc": fields(FitConfig, "seed") | {"ensemble"},
        "dagger": fields(
            DAggerConfig,
            "scenario",
            "expert",
            "init",
            "dataset",
            "out",
            "fit",
            "n_workers",
            "overwrite",
            "progress",
        )
        | fields(FitConfig, "seed"),  # fitting keys: DAgger's own, over [bc]'s
        "ppo": tuning | {"init"},
        "continuous": {"enabled", "expert", "episodes", "action_noise"},
        "sac": tuning,
        **{algorithm: tuning | {"enabled"} for algorithm in VALUE_BASED_TRACKS},
        "scratch": {"ppo", "sac", *VALUE_BASED_TRACKS},
        "eval": fields(
            EvalConfig,
            "scenario",
            "policies",
            "out",
            "n_workers",
            "overwrite",
            "reference_cache",
            "progress",
            "fail_below",
            "fail_above",
        ),
    }


def _field_types() -> dict[str, dict[str, Any]]:
    """The type each key of each section must have, from its stage config's annotations."""
    from typing import get_type_hints

    from drive.bc import FitConfig
    from drive.collect import CollectConfig
    from drive.dagger import DAggerConfig
    from drive.evaluate import EvalConfig
    from drive.finetune import FinetuneConfig

    hints = {
        cls: get_type_hints(cls)
        for cls in (FitConfig, CollectConfig, DAggerConfig, EvalConfig, FinetuneConfig)
    }
    collect = {"expert": str, "episodes": int, "action_noise": float, "noise_actions": tuple[str, ...]}
    return {
        "": {"name": str, "seed": int, "workers": int},
        "scenario": get_type_hints(ScenarioConfig),
        "collect": collect,
        "bc": {**hints[FitConfig], "ensemble": int},
        "dagger": {**hints[DAggerConfig], **hints[FitConfig]},
        "ppo": {**hints[FinetuneConfig], "init": str},
        "continuous": {**collect, "enabled": bool},
        "sac": hints[FinetuneConfig],
        **{algorithm: {**hints[FinetuneConfig], "enabled": bool} for algorithm in VALUE_BASED_TRACKS},
        "scratch": {name: bool for name in ("ppo", "sac", *VALUE_BASED_TRACKS)},
        "eval": hints[EvalConfig],
    }


def _expected(hint: Any) -> tuple[str, Callable[[Any], bool]] | None:
    """A type's name for messages and a test of a TOML value against it (None: a type TOML cannot hold)."""
    import types
    from typing import Literal, Union, get_args, get_origin

    if get_origin(hint) in (Union, types.UnionType):
        hint = next(a for a in get_args(hint) if a is not type(None))
    if get_origin(hint) is Literal:
        choices = get_args(hint)
        return "one of " + ", ".join(map(repr, choices)), lambda v: v in choices
    if hint is bool:
        return "true or false", lambda v: isinstance(v, bool)
    if hint is int:
        return "a whole number", lambda v: isinstance(v, int) and not isinstance(v, bool)
    if hint is float:
        return "a number", lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
    if hint in (str, Path):
        return "a string", lambda v: isinstance(v, str)
    if get_origin(hint) is tuple:
        item = _expected(get_args(hint)[0])
        if item is None:
            return "a list", lambda v: isinstance(v, list)
        name, fits = item
        return f"a list of items each {name}", lambda v: isinstance(v, list) and all(map(fits, v))
    return None


def _check_types(data: dict[str, Any], path: Path) -> None:
    """One line naming the key and the type it needs, for every value of the wrong type."""
    for section, types in _field_types().items():
        values = data if section == "" else data.get(section, {})
        for key, value in values.items():
            if section == "" and isinstance(value, dict):
                continue  # a section, checked on its own
            check = _expected(types[key]) if key in types else None
            if check is not None and not check[1](value):
                where = key if section == "" else f"[{section}] {key}"
                raise ValueError(f"{path}: {where} = {value!r} is not {check[0]}")


def _key(settings: dict[str, Any], inputs: list[str]) -> str:
    blob = json.dumps(
        {"settings": settings, "inputs": inputs, "drive": drive.__version__}, sort_keys=True, default=str
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def recorded_as_now(
    record: dict[str, Any], settings: dict[str, Any], defaults: dict[str, Any], input_keys: list[str]
) -> bool:
    """Whether a stage's record describes the stage as configured now, though its key differs: recorded by this
    drive from the same inputs, before some settings existed, and those settings are at their defaults now. A
    stage that ran before a setting existed ran as its default does, so it need not run again."""
    if record.get("drive") != drive.__version__ or record.get("input_keys") != input_keys:
        return False
    return with_defaults(record.get("settings") or {}, defaults) == settings


class _Runner:
    """Runs stages in order, skipping those whose recorded key matches."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.keys: dict[str, str] = {}
        self.timings: dict[str, float] = {}
        self.skipped: list[str] = []

    def folder(self, name: str) -> Path:
        return self.root / "stages" / name

    def stage(
        self,
        name: str,
        config: Any,
        inputs: list[str],
        run: Callable[[Path, bool], object],
        also: dict[str, Any] | None = None,
    ) -> Path:
        """Run stage `name` of `config` (and the settings `also` adds to its key) unless its record matches."""
        out = self.folder(name)
        settings = _canonical({**_settings(config), **(also or {})})
        input_keys = [self.keys[i] for i in inputs]
        key = _key(settings, input_keys)
        record = out / STAGE_FILE
        recorded = read_json(record) if record.is_file() else {}
        from drive.bc import recorded_defaults  # late, as the stage configs are: drive.bc brings torch

        if recorded.get("key") == key or (
            recorded
            and recorded_as_now(
                recorded, settings, _canonical(recorded_defaults(_settings(type(config)()))), input_keys
            )
        ):
            # Downstream stages were keyed on the recorded key: keep it, so they match too.
            self.keys[name] = recorded["key"]
            logger.info("stage %s: up to date (key %s), skipped", name, recorded["key"])
            self.skipped.append(name)
            return out
        self.keys[name] = key
        started = self.root / "stages" / f".{name}.key"
        resume = (
            started.is_file() and started.read_text() == key
        )  # same stage, killed part-way: let it resume
        if not resume and out.exists():
            shutil.rmtree(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        started.write_text(key)
        logger.info("stage %s: %s (key %s)", name, "resuming" if resume else "running", key)
        start = time.perf_counter()
        run(out, resume)
        self.timings[name] = time.perf_counter() - start
        write_json(
            record,
            {
                "key": key,
                "settings": settings,
                "inputs": inputs,
                "input_keys": input_keys,
                "drive": drive.__version__,
                "seconds": self.timings[name],
            },
        )
        started.unlink()
        return out


def run_pipeline(config: PipelineConfig, root: Path | None = None, *, progress: bool = True) -> Path:
    """Run (or resume) every stage of `config` under `root` (default runs/NAME); returns the report folder."""
    from drive.bc import BCConfig, FitConfig, train_bc
    from drive.collect import CollectConfig, collect
    from drive.dagger import CLASS_BALANCE, DAggerConfig, run_dagger
    from drive.evaluate import EvalConfig
    from drive.finetune import FinetuneConfig, finetune
    from drive.report import compare_reports

    config.stage_configs()  # every setting checked before anything is written
    ppo_settings = dict(config.ppo)
    ppo_init = ppo_settings.pop("init", "dagger")
    root = Path(root or Path("runs") / config.name)
    if root.exists() and not root.is_dir():
        raise RunError(f"--run-dir {root} is a file, not a folder: choose another --run-dir")
    lock = FolderLock(root)  # held until the pipeline returns: one pipeline per run folder
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as failure:
        raise RunError(f"cannot create {root} ({failure.strerror}): choose another --run-dir") from None
    write_json(
        root / "config.json", {"config": config.to_dict(), "source": str(config.source), **provenance()}
    )
    scenario = ScenarioConfig(**config.scenario)
    continuous = scenario.replace(action="continuous")
    runner = _Runner(root)
    workers = config.workers
    fit = lambda section: FitConfig(seed=config.seed, **section)

    def collect_stage(name: str, section: str, on: ScenarioConfig) -> Path:
        settings = config.collection(section)
        expert = settings["expert"]
        collection = CollectConfig(
            scenario=on,
            seed=config.seed,
            **settings,
            out=runner.folder(name) / "dataset",
            n_workers=workers,
            progress=progress,
        )
        # The expert's thresholds are part of the key: a retuned expert recollects.
        return runner.stage(
            name,
            collection,
            [],
            lambda out, resume: collect(replace(collection, resume=resume and collection.out.exists())),
            also={"expert_settings": expert_settings(expert, on)},
        )

    def bc_stage(name: str, data_stage: str, algorithm: Algorithm) -> Path:
        """Behavioural cloning of stage `data_stage`'s demonstrations, for `algorithm`'s policy."""
        cloning = BCConfig(
            dataset=runner.folder(data_stage) / "dataset",
            out=runner.folder(name) / "policy",
            algorithm=algorithm,
            # Only a fit of action probabilities averages members: the discrete BC's [bc] ensemble key.
            ensemble=config.bc.get("ensemble") if ALGORITHMS[algorithm].bc_loss == "likelihood" else None,
            fit=fit(config.bc_fit()),
            progress=progress,
        )
        # A stage killed before BC opened its folder has nothing to resume.
        resumed = lambda out, resume: train_bc(replace(cloning, resume=resume and cloning.out.exists()))
        return runner.stage(name, cloning, [data_stage], resumed)

    def finetune_stage(
        name: str, algorithm: Algorithm, on: ScenarioConfig, init_stage: str | None, settings: dict[str, Any]
    ) -> Path:
        """Fine-tune the policy of stage `init_stage`, or train from scratch when it is None."""
        extra = (
            {"critic_warmup_steps": 0, "kl_weight": 0.0, "pretrain_steps": 0} if init_stage is None else {}
        )
        init = runner.folder(init_stage) / "policy" if init_stage else None
        tuning = FinetuneConfig(
            algorithm=algorithm,
            scenario=on,
            init=init,
            out=runner.folder(name) / "policy",
            seed=config.seed,
            n_eval_workers=workers,
            progress=progress,
            **{**settings, **extra},
        )
        inputs = [init_stage] if init_stage else []
        return runner.stage(name, tuning, inputs, lambda out, resume: finetune(tuning))

    teacher = config.collection("collect")["expert"]
    collect_stage("collect", "collect", scenario)
    bc = bc_stage("bc", "collect", "ppo")
    dagger_settings, dagger_fit = config.dagger_settings()
    aggregation = DAggerConfig(
        scenario=scenario,
        expert=teacher,
        init=bc / "policy",
        out=runner.folder("dagger") / "policy",
        fit=fit({"class_balance": CLASS_BALANCE, **config.bc_fit(), **dagger_fit}),
        n_workers=workers,
        progress=progress,
        **dagger_settings,
    )
    # The labeller's thresholds are part of the key: a retuned expert relabels.
    dagger = runner.stage(
        "dagger",
        aggregation,
        ["bc"],
        lambda out, resume: run_dagger(aggregation),
        also={"expert_settings": expert_settings(teacher, scenario)},
    )
    ppo = finetune_stage("ppo-finetune", "ppo", scenario, ppo_init, ppo_settings)
    # Evaluated as LABEL=PATH, so reports name policies by their role.
    policies: dict[str, list[str]] = {
        "discrete": [
            teacher,
            f"bc={bc / 'policy'}",
            f"dagger={dagger / 'policy'}",
            f"ppo-finetuned={ppo / 'policy'}",
        ]
    }
    if config.scratch.get("ppo", True):
        scratch = finetune_stage("ppo-scratch", "ppo", scenario, None, ppo_settings)
        policies["discrete"].append(f"ppo-scratch={scratch / 'policy'}")
    if config.continuous.get("enabled", True):
        expert = config.collection("continuous")["expert"]
        collect_stage("collect-continuous", "continuous", continuous)
        cont_bc = bc_stage("bc-continuous", "collect-continuous", "sac")
        sac = finetune_stage("sac-finetune", "sac", continuous, "bc-continuous", config.sac)
        policies["continuous"] = [
            expert,
            f"bc-continuous={cont_bc / 'policy'}",
            f"sac-finetuned={sac / 'policy'}",
        ]
        if config.scratch.get("sac", True):
            sac_scratch = finetune_stage(
                "sac-scratch", "sac", continuous, None, {**config.sac, "demo_ratio": 0.0}
            )
            policies["continuous"].append(f"sac-scratch={sac_scratch / 'policy'}")

    # The value-based family: BC of its own network on its track's demonstrations, then fine-tuning with those
    # demonstrations in the replay (DQfD, TD3+BC); from scratch where [scratch] asks.
    for algorithm, track in VALUE_BASED_TRACKS.items():
        section = config.value_based(algorithm)
        if section is None:
            continue
        data_stage, on = ("collect", scenario) if track == "discrete" else ("collect-continuous", continuous)
        cloned = bc_stage(f"bc-{algorithm}", data_stage, algorithm)
        demos = {"demo_dataset": runner.folder(data_stage) / "dataset"}
        tuned = finetune_stage(
            f"{algorithm}-finetune", algorithm, on, f"bc-{algorithm}", {**section, **demos}
        )
        policies[track] += [
            f"bc-{algorithm}={cloned / 'policy'}",
            f"{algorithm}-finetuned={tuned / 'policy'}",
        ]
        if config.scratch.get(algorithm, True):
            scratch_run = finetune_stage(
                f"{algorithm}-scratch", algorithm, on, None, {**section, "demo_ratio": 0.0}
            )
            policies[track].append(f"{algorithm}-scratch={scratch_run / 'policy'}")

    # What each learned policy is judged against besides its track's expert: where it started from.
    started_from = {
        "dagger": "bc",
        "ppo-finetuned": ppo_init,
        "sac-finetuned": "bc-continuous",
        **{f"{algorithm}-finetuned": f"bc-{algorithm}" for algorithm in VALUE_BASED_TRACKS},
    }
    reports = []
    for track, specs in policies.items():
        name = f"eval-{track}"
        evaluation = EvalConfig(
            scenario=scenario if track == "discrete" else continuous,
            policies=tuple(specs),
            out=runner.folder(name) / "report",
            n_workers=workers,
            progress=progress,
            **{"bucket_by": (specs[0], specs[1].split("=", 1)[0]), **config.eval},  # the expert's and BC's
        )
        inputs = [stage for stage in runner.keys if stage not in ("collect", "collect-continuous")]
        report = runner.stage(name, evaluation, inputs, functools.partial(_evaluate_stage, evaluation))
        reports.append(report / "report")
    final = root / "report"
    if len(reports) > 1:
        compare_reports(reports, final, overwrite=True, across_action_kinds=True)
    else:
        copy_tree(reports[0], final)
    specs = [spec for track in policies.values() for spec in track]
    write_text(root / HEADLINE_FILE, headline_table(read_json(final / "summary.json"), specs))
    write_text(root / VERDICT_FILE, verdict(reports, started_from, RIVALS))
    write_json(
        root / "pipeline.json",
        {
            "stages": runner.keys,
            "seconds": runner.timings,
            "skipped": runner.skipped,
            "report": str(final),
            "headline": str(root / HEADLINE_FILE),
            "verdict": str(root / VERDICT_FILE),
        },
    )
    lock.release()
    return final


def _evaluate_stage(evaluation: Any, out: Path, resume: bool) -> None:
    from drive.evaluate import evaluate

    evaluate(replace(evaluation, overwrite=not resume))


def _environment_steps(spec: str) -> str:
    """What a policy cost in environment steps: RL steps, and the expert-labelled frames it imitated."""
    from drive.policies import read_card

    path = Path(spec.partition("=")[2]) if "=" in spec else None
    card = read_card(path) if path is not None else {}
    if not card:
        return "- (expert)"
    labelled = (card.get("dataset") or {}).get("frames")
    imitation = f"{labelled:,} expert-labelled" if labelled else ""
    if card.get("kind") != "finetune":
        return imitation
    training = card["training"]
    rl = f"{training['total_timesteps']:,} RL (best at {card['best']['step']:,})"
    return f"{rl} + {imitation}" if imitation else rl


def headline_table(summary: dict[str, Any], specs: list[str]) -> str:
    """The headline results as Markdown: every policy on the same held-out seeds, each figure with its 95% interval."""

    def cell(stats: dict[str, Any], key: str, scale: float = 1.0, unit: str = "", digits: int = 2) -> str:
        low, high = stats[f"{key}_ci"]
        return f"{scale * stats[key]:.{digits}f}{unit} [{scale * low:.{digits}f}, {scale * high:.{digits}f}]"

    first, last = summary["seeds"]
    lines = [
        f"Held-out seeds {first}-{last} ({last - first + 1} episodes per policy) on {summary['scenario']}; "
        "95% intervals (Wilson for rates, bootstrap for means). Returns sum rewards per decision, so the "
        "discrete track (meta-actions) and the continuous one (acceleration and steering) are compared within "
        "their own track only.",
        "",
        "| policy | environment steps | collision rate | return | score | autonomy | graded comfort |",
        "|---|---|---|---|---|---|---|",
    ]
    for spec, (label, stats) in zip(specs, summary["policies"].items(), strict=True):
        lines.append(
            f"| {label} | {_environment_steps(spec)} | {cell(stats, 'collision_rate', 100, '%', 1)} | "
            f"{cell(stats, 'return_mean')} | "
            f"{cell(stats, 'score', digits=3)} | {cell(stats, 'autonomy_pct', unit='%', digits=1)} | "
            f"{cell(stats, 'comfort_pct', unit='%', digits=1)} |"
        )
    return "\n".join(lines) + "\n"


def paired_verdict(rows: dict[str, list[dict[str, Any]]], label: str, other: str) -> str:
    """`label` against `other` on the same seeds, in words: collisions with McNemar's p-value, return with
    the paired bootstrap's."""
    import numpy as np

    from drive.stats import mcnemar_p, paired_bootstrap

    base = {r["seed"]: r for r in rows[other]}
    pairs = [(r, base[r["seed"]]) for r in rows[label] if r["seed"] in base]
    crashed = [(bool(r["collision"]), bool(b["collision"])) for r, b in pairs]
    p_collision = mcnemar_p(sum(c and not d for c, d in crashed), sum(d and not c for c, d in crashed))
    returns = np.array([[float(r["return"]), float(b["return"])] for r, b in pairs]).reshape(-1, 2)
    _, _, p_return = paired_bootstrap(returns[:, 0] - returns[:, 1], rng=np.random.default_rng(0))
    rate = {label: np.mean([c for c, _ in crashed]), other: np.mean([d for _, d in crashed])}
    mean = {label: returns[:, 0].mean(), other: returns[:, 1].mean()}

    def judged(p: float, better: bool) -> str:
        return ("better" if better else "worse") if p < 0.05 else "not separable"

    def shown(p: float) -> str:  # 2,000 resamples resolve a p-value to 0.001
        return "p<0.001" if p < 0.001 else f"p={p:.2g}"

    return (
        f"vs {other}: collisions {100 * rate[label]:.1f}% vs {100 * rate[other]:.1f}% "
        f"({judged(p_collision, rate[label] < rate[other])}, McNemar {shown(p_collision)}), "
        f"return {mean[label]:.2f} vs {mean[other]:.2f} ({judged(p_return, mean[label] > mean[other])}, "
        f"{shown(p_return)})"
    )


def verdict(reports: list[Path], started_from: dict[str, str], rivals: dict[str, str] | None = None) -> str:
    """What each stage achieved, one line per learned policy: its collisions against its track's expert, against
    the policy it started from and against its rival (another family from the same demonstrations), on the same
    held-out seeds (counting mode, the policy alone)."""
    import pandas as pd

    lines = []
    for report in reports:
        table = pd.read_parquet(report / "episodes.parquet")
        table = table[table["mode"] == "counting"]
        labels = list(dict.fromkeys(table["policy"]))
        rows = {label: table[table["policy"] == label].to_dict("records") for label in labels}
        expert = labels[0]
        episodes = len(rows[expert])
        lines.append(f"{expert} track, {episodes:,} held-out episodes per policy, the same seeds for all:")
        width = max(len(label) for label in labels)
        for label in labels[1:]:
            lines.append(f"  {label:<{width}}  {paired_verdict(rows, label, expert)}")
            for other in (started_from.get(label, ""), (rivals or {}).get(label, "")):
                if other in rows:
                    lines.append(f"  {'':<{width}}  {paired_verdict(rows, label, other)}")
    return "\n".join(lines) + "\n"
