"""A training run's configuration: presets, overrides by name, and validation that stops at start.

A run is four parts, each validated here before anything compiles:

- ``run``     :class:`RunConfig`: host-loop settings (chunks, seeds, evaluation and checkpoint intervals);
- ``train``   :class:`findjax.train.fused.TrainConfig`: shapes and loop lengths (one compiled program per value),
              with its nested ``learner`` (:class:`LearnerConfig`), ``imperfection``, ``layout`` and ``sim``;
- ``hparams`` :class:`findjax.rl.config.Hparams`: traced learner values (sweepable under ``vmap``);
- ``loop``    :class:`findjax.agent.loop.LoopParams`: traced loop values (curriculum eps and on/off, noise rates).

Overrides are ``section.field=value`` strings (``train.learner.utd=4``, ``hparams.gate_on=0``, ``loop.eps=0.1``,
``run.eval_every=2000``) or the same as a nested dict (a JSON config file). An unknown key, a value of the wrong
type or an impossible value (``train.window=0``, ``loop.eps=1.5``) raises :class:`ConfigError` naming the field.
"""
from __future__ import annotations

import dataclasses
import json
import math
import re
from typing import Any, Mapping, NamedTuple

import jax.numpy as jnp

from findjax.agent.loop import LoopParams
from findjax.rl.config import Hparams, LearnerConfig, default_hparams, ee_pose_space
from findjax.sim.workspace import SimConfig


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type or impossible; the message names the field."""


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Host-loop settings of ``findjax train``.

    Units: an "online step" is one transition of one workspace (the paper's unit on one robot), so one vectorised
    step of ``W`` workspaces adds ``W`` online steps.
    """

    chunks: int = 6               # jitted chunks to run (each ``train.chunk_steps`` vectorised steps)
    seeds: int = 1                # independent seeds, vmapped in one program
    seed: int = 0                 # seed of the first; seed i uses fold_in(PRNGKey(seed), i)
    eval_every: int = 0           # online steps between independent evaluations (0: only at start and end)
    eval_rollouts: int = 4        # evaluation episodes per task (the paper: 20); exact oracle judge; 0: no evaluation
    # after the last chunk: the trained policies on this many fresh layouts per task (0: none), into
    # final_eval.json; more than the curve's points use, so a seed's final mean has a standard error near a point
    final_eval_rollouts: int = 0
    init_curriculum_from_eval: bool = True  # the curriculum's histories start from the first evaluation's outcomes
    checkpoint_every: int = 1     # chunks between checkpoints (0: only at the end)
    keep_checkpoints: int = 2
    # demonstrations in the offline buffer (each batch's hparams.offline_fraction comes from it; the paper: 50
    # per task): ``demos`` a LeRobot v3.0 dataset folder (``findjax demos``), else ``demos_per_task`` scripted-expert
    # episodes per task recorded in the run's simulator at the start (0 and "": none, the buffer stays empty).
    # Either way the frozen base policy relabels their base actions, as the paper does.
    demos: str = ""
    demos_per_task: int = 0

    def __post_init__(self):
        for name in ("chunks", "seeds", "keep_checkpoints"):
            _need(getattr(self, name) >= 1, f"run.{name}", "must be >= 1", getattr(self, name))
        for name in ("seed", "eval_every", "eval_rollouts", "final_eval_rollouts", "checkpoint_every",
                     "demos_per_task"):
            _need(getattr(self, name) >= 0, f"run.{name}", "must be >= 0", getattr(self, name))


def _need(cond: bool, field: str, what: str, value: Any):
    if not cond:
        raise ConfigError(f"{field}: {what}, got {value!r}")


# The residual learner's settings of both presets (the gpu preset's actor: DEMO_BC_HPARAMS below): ResFiT's
# residual TD3 regime (a fixed exploration std of 0.05, no entropy term, the actor 300x slower than the critic
# and idle for the first 10k critic updates) on REDQ's ensemble. The REDQ / RLPD defaults of findjax.rl.config
# (a learned temperature, entropy in the backup, actor at the critic's 3e-4) and faster actors collapsed the base
# policy on the H100 (experiments/NOTES.md, "Training"): mean success 0.58 -> 0.2-0.33 within
# 0.2-1.3M online steps; these stayed at the base's level.
RESIDUAL_LEARNER = dict(fixed_std=0.05, learn_temperature=False, backup_entropy=False)
RESIDUAL_HPARAMS = dict(actor_lr=1e-6, actor_warmup=10_000, init_temperature=1e-6)
# The gpu preset's actor on top of them (experiments/NOTES.md, "Training", CPU, one seed): the
# scripted demonstrations in the offline half (the paper's 50 per task), a TD3+BC term that dominates the actor's
# Q (weight 100), the actor at 1e-4 after 5,000 critic-only updates, faster targets (tau 0.05). With the default
# base policy (mostly systematic errors) its 285k-step checkpoint read 0.78 (gate on) / 0.80 (gate off) against
# 0.61 / 0.63 with the residual off on the same layouts; the ResFiT settings alone held the base at its level.
DEMO_BC_HPARAMS = dict(bc_weight=100.0, actor_lr=1e-4, actor_warmup=5_000, tau=0.05)

PRESETS: dict[str, dict] = {
    # finishes on a laptop CPU in minutes (most of it compiling); the actor waits 200 critic updates, not 10k
    "cpu": {
        "run": dict(chunks=6, eval_every=800, eval_rollouts=2),
        "train": dict(num_workspaces=4, chunk_steps=50, min_online=64, online_capacity=20_000,
                      learner=dict(hidden=(64, 64), batch_size=64, utd=2, actor_every=2, **RESIDUAL_LEARNER)),
        "hparams": dict(RESIDUAL_HPARAMS, actor_warmup=200),
    },
    # one GPU: 256 workspaces per member, the paper's learner sizes (UTD 20, batch 256, 2 x 256), 40 chunks of 100
    # vectorised steps = 1.024M online steps per member; 21 evaluation points of 20 rollouts per task (the paper's
    # count) and a final evaluation of 150 per task (a seed's 8-task mean then has a standard error of about 1.4
    # points at p ~ 0.6). For the 3 x 5 study (15 members in one program) the H100 sweeps' figures
    # (2.0 s per chunk at 4 members, 2.9 s at 8; evaluations 3.5 s / 4.4 s; ~170 s of compiling on a cold cache)
    # extrapolate to ~10 minutes: run it with --time-budget, which stops early, still evaluates, and resumes.
    "gpu": {
        "run": dict(chunks=40, eval_every=51_200, eval_rollouts=20, final_eval_rollouts=150, checkpoint_every=0,
                    demos_per_task=50),
        "train": dict(num_workspaces=256, chunk_steps=100, min_online=4096, online_capacity=500_000,
                      learner=dict(hidden=(256, 256), batch_size=256, utd=20, actor_every=20, **RESIDUAL_LEARNER)),
        "hparams": dict(RESIDUAL_HPARAMS, **DEMO_BC_HPARAMS),
    },
    # one member, 4096 workspaces, one GPU (H100 / H200): the gpu preset's per-update learner (ResFiT's residual
    # regime, the demonstrations and the TD3+BC actor), its batch grown 32x and its UTD halved so that the replay
    # ratio (rows sampled per transition inserted) stays at the gpu preset's 20 (10 x 8192 / 4096) while the
    # critic updates per vectorised step halve (10: the targets, tau 0.05 per update, move half as far per step of
    # the workspaces). Critic updates per transition: 0.0024 (gpu preset: 0.078). The curriculum's window holds
    # ~2 episodes of every workspace (K = 1024 per task: experiments/curriculum_scale.py). 2M online rows x 564 B =
    # 1.1 GB. The actor's rate stays at 1e-4: at 1e-3 it climbed faster, then fell back (experiments/RESULTS.md,
    # "FIND at scale"). Run it with --time-budget / --resume.
    "scale": {
        "run": dict(chunks=400, eval_every=1_638_400, eval_rollouts=32, final_eval_rollouts=32, checkpoint_every=0,
                    demos_per_task=50),
        "train": dict(num_workspaces=4096, chunk_steps=50, min_online=65_536, online_capacity=2_000_000,
                      window_episodes=2.0,
                      learner=dict(hidden=(256, 256), batch_size=8192, utd=10, actor_every=10, **RESIDUAL_LEARNER)),
        "hparams": dict(RESIDUAL_HPARAMS, **DEMO_BC_HPARAMS),
    },
}


class Resolved(NamedTuple):
    run: RunConfig
    train: Any  # TrainConfig (imported lazily: fused imports the simulator)
    hparams: Hparams
    loop: LoopParams
    overrides: dict  # the nested overrides applied on top of the preset
    preset: str


def parse_overrides(items) -> dict:
    """``["train.learner.utd=4", "loop.eps=0.1"]`` -> nested dict; values parsed as JSON where they parse."""
    out: dict = {}
    for item in items or ():
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected section.field=value")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        if len(parts) < 2 or not all(parts):
            raise ConfigError(f"override {item!r}: the key must name a section and a field, e.g. loop.eps")
        try:
            val = json.loads(raw)
        except json.JSONDecodeError:
            val = raw
        d = out
        for p in parts[:-1]:
            d = d.setdefault(p, {})
            if not isinstance(d, dict):
                raise ConfigError(f"override {item!r}: {p} is set both as a value and as a section")
        d[parts[-1]] = val
    return out


_VARIANT_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+-]*")


def _split_top(text: str) -> list[str]:
    """``text`` split at the commas outside brackets, braces and double quotes; ValueError if they do not close."""
    parts, depth, quoted, start, i = [], 0, False, 0, 0
    while i < len(text):
        ch = text[i]
        if quoted:
            if ch == "\\":
                i += 1
            elif ch == '"':
                quoted = False
        elif ch == '"':
            quoted = True
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
            if depth < 0:
                raise ValueError(f"{ch!r} without its opening bracket")
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
        i += 1
    if quoted or depth:
        raise ValueError("a quote or bracket that does not close")
    parts.append(text[start:])
    return parts


def parse_variants(items) -> dict | None:
    """``["full", "no_gate:hparams.gate_on=0,loop.eps=0.1"]`` -> ``{name: nested overrides}`` (None without items).

    A spec is ``NAME`` or ``NAME:SECTION.FIELD=VALUE,...``; values parse as JSON where they do, so a list value
    keeps its commas (``gate_on=[0,1]``). Names are letters, digits and ``_ . + -``, unique, never empty; a field
    set twice in one spec is refused. Every error is a :class:`ConfigError` that names the variant and shows the
    whole spec."""
    if not items:
        return None
    out: dict = {}
    for item in items:
        spec = str(item)
        name, colon, rest = spec.partition(":")
        name = name.strip()

        def bad(what: str, name=name, spec=spec):
            who = f"variant {name!r}" if name else "variant"
            return ConfigError(f"{who} (--variant {spec!r}): {what}")

        if not name:
            raise bad("the name is empty (NAME or NAME:SECTION.FIELD=VALUE,...)")
        if "=" in name:
            raise bad(name="", what="no name before the overrides "
                                    "(NAME:SECTION.FIELD=VALUE,..., e.g. no_gate:hparams.gate_on=0)")
        if not _VARIANT_NAME.fullmatch(name):
            raise bad("a name is letters, digits and _ . + - (starting with a letter, digit or _)")
        if name in out:
            raise bad(f"the name {name!r} is given twice (every variant needs its own name)")
        if colon and not rest.strip():
            raise bad("nothing after ':' (NAME:SECTION.FIELD=VALUE,...)")
        try:
            pieces = _split_top(rest) if colon else []
        except ValueError as e:
            raise bad(str(e)) from None
        over: dict = {}
        seen: set[str] = set()
        for piece in pieces:
            piece = piece.strip()
            if not piece:
                raise bad("an empty override between commas")
            key = piece.split("=", 1)[0].strip()
            if key in seen:
                raise bad(f"{key} is set twice")
            seen.add(key)
            try:
                over = merge(over, parse_overrides([piece]))
            except ConfigError as e:
                raise bad(str(e)) from None
            if key.split(".")[0] not in ("hparams", "loop"):
                raise bad(f"{key}: only hparams.* and loop.* values can differ between variants (the rest set "
                          f"the one compiled program's shapes; give them with --set)")
        out[name] = over
    return out


def merge(base: Mapping, over: Mapping) -> dict:
    out = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in base.items()}
    for k, v in over.items():
        out[k] = merge(out.get(k, {}) or {}, v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def _coerce(field: str, value: Any, default: Any) -> Any:
    """``value`` as the type of ``default`` (JSON gives lists for tuples, ints for floats), or a ConfigError."""
    if isinstance(default, bool):
        if isinstance(value, bool) or value in (0, 1):
            return bool(value)
        raise ConfigError(f"{field}: a bool expected, got {value!r}")
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{field}: an integer expected, got {value!r}")
        return value
    if isinstance(default, float) or default is None and isinstance(value, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{field}: a number expected, got {value!r}")
        return float(value)
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{field}: a list expected, got {value!r}")
        if default and len(value) != len(default) and not field.endswith("hidden"):
            raise ConfigError(f"{field}: {len(default)} values expected, got {len(value)}")
        inner = default[0] if default else value[0] if value else 0
        return tuple(_coerce(f"{field}[{i}]", v, inner) for i, v in enumerate(value))
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{field}: a string expected, got {value!r}")
        return value
    return value


def _build_dataclass(cls, field: str, values: Mapping, nested: Mapping[str, Any] | None = None,
                     fixed: Mapping[str, Any] | None = None):
    """``cls(**values)`` with names and types checked against its fields; ``nested`` builds sub-dataclasses;
    ``fixed`` fields are set by findjax, not configurable."""
    if not isinstance(values, Mapping):
        raise ConfigError(f"{field}: a section (mapping) expected, got {values!r}")
    fixed = dict(fixed or {})
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in fixed}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ConfigError(f"{field}: unknown field(s) {', '.join(f'{field}.{u}' for u in unknown)}; "
                          f"known: {sorted(fields)}")
    kw = dict(fixed)
    for name, v in values.items():
        if nested and name in nested:
            kw[name] = nested[name](f"{field}.{name}", v)
            continue
        f = fields[name]
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        kw[name] = _coerce(f"{field}.{name}", v, default)
    try:
        return cls(**kw)
    except ConfigError:
        raise
    except (ValueError, TypeError) as e:
        # a check inside the class names the field as ``ClassName.field``: the user types ``section.field``
        msg = str(e).replace(f"{cls.__name__}.", f"{field}.")
        raise ConfigError(msg if msg != str(e) else f"{field}: {e}") from None


def _check_hparams(hp: Mapping) -> None:
    pos = ("critic_lr", "actor_lr", "temp_lr", "init_temperature")
    for k in pos:
        if k in hp:
            _need(math.isfinite(hp[k]) and hp[k] > 0, f"hparams.{k}", "must be finite and > 0", hp[k])
    checks = {
        "gamma": (lambda v: 0 <= v < 1, "must be in [0, 1)"),
        "tau": (lambda v: 0 < v <= 1, "must be in (0, 1]"),
        "residual_scale": (lambda v: 0 <= v <= 1 and math.isfinite(v), "must be in [0, 1]"),
        "gripper_scale": (lambda v: v >= 0 and math.isfinite(v), "must be finite and >= 0"),
        "gate_on": (lambda v: v in (0.0, 1.0), "must be 0 or 1"),
        "offline_fraction": (lambda v: 0 <= v <= 1, "must be in [0, 1]"),
        "critic_weight_decay": (lambda v: v >= 0, "must be >= 0"),
        "actor_weight_decay": (lambda v: v >= 0, "must be >= 0"),
        "max_grad_norm": (lambda v: v > 0, "must be > 0 (inf: no clipping)"),
        "gate_delta": (lambda v: math.isfinite(v), "must be finite"),
        "target_entropy": (lambda v: math.isfinite(v), "must be finite"),
        "actor_warmup": (lambda v: v >= 0 and math.isfinite(v), "must be finite and >= 0"),
        "explore_scale": (lambda v: v > 0 and math.isfinite(v), "must be finite and > 0"),
        "bc_weight": (lambda v: v >= 0 and math.isfinite(v), "must be finite and >= 0"),
    }
    for k, (ok, what) in checks.items():
        if k in hp:
            _need(ok(hp[k]), f"hparams.{k}", what, hp[k])


def _check_loop(lp: Mapping) -> None:
    if "eps" in lp:
        _need(0 < lp["eps"] <= 1, "loop.eps", "must be in (0, 1]", lp["eps"])
    for k in ("judge_fp", "judge_fn", "feas_ff", "feas_fi"):
        if k in lp:
            _need(0 <= lp[k] <= 1, f"loop.{k}", "a rate in [0, 1]", lp[k])


def _numbers(section: str, values: Mapping, known: tuple[str, ...], bools: tuple[str, ...] = ()) -> dict:
    if not isinstance(values, Mapping):
        raise ConfigError(f"{section}: a section (mapping) expected, got {values!r}")
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(f"{section}: unknown field(s) {', '.join(f'{section}.{u}' for u in unknown)}; "
                          f"known: {sorted(known)}")
    out = {}
    for k, v in values.items():
        if k in bools:
            out[k] = float(_coerce(f"{section}.{k}", v, True))
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{section}.{k}: a number expected, got {v!r}")
        else:
            out[k] = float(v)
    return out


def resolve(preset: str = "cpu", overrides: Mapping | None = None) -> Resolved:
    """Preset + overrides -> validated (RunConfig, TrainConfig, Hparams, LoopParams). Raises ConfigError."""
    from findjax.policy.base import Imperfection
    from findjax.sim.layouts import LayoutConfig
    from findjax.train.fused import TrainConfig

    if preset not in PRESETS:
        raise ConfigError(f"preset: one of {sorted(PRESETS)}, got {preset!r}")
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - {"run", "train", "hparams", "loop"})
    if unknown:
        raise ConfigError(f"unknown section(s) {unknown}; known: run, train, hparams, loop")
    cfg = merge(PRESETS[preset], overrides)

    run = _build_dataclass(RunConfig, "run", cfg.get("run", {}))

    sim_default = SimConfig()
    space = ee_pose_space(pos_low=sim_default.ee_low, pos_high=sim_default.ee_high)

    def learner(field, v):
        if isinstance(v, Mapping) and "action_space" in v:
            raise ConfigError(f"{field}.action_space: set by the simulator's workspace box, not configurable here")
        return _build_dataclass(LearnerConfig, field, v, fixed={"action_space": space})

    def sub(cls):
        return lambda field, v: _build_dataclass(cls, field, v)

    train = _build_dataclass(TrainConfig, "train", cfg.get("train", {}),
                             {"learner": learner, "sim": sub(SimConfig), "layout": sub(LayoutConfig),
                              "imperfection": _imperfection(Imperfection)})

    hp_over = _numbers("hparams", cfg.get("hparams", {}), Hparams._fields)
    _check_hparams(hp_over)
    hp = default_hparams(train.learner, **hp_over)
    lp_over = _numbers("loop", cfg.get("loop", {}), LoopParams._fields, bools=("use_curriculum",))
    _check_loop(lp_over)
    lp = LoopParams(**{k: (jnp.bool_(v > 0.5) if k == "use_curriculum" else jnp.float32(v))
                       for k, v in lp_over.items()})
    return Resolved(run, train, hp, lp, overrides, preset)


def _imperfection(cls):
    def build(field, v):
        if not isinstance(v, Mapping):
            raise ConfigError(f"{field}: a section (mapping) expected, got {v!r}")
        unknown = sorted(set(v) - set(cls._fields))
        if unknown:
            raise ConfigError(f"{field}: unknown field(s) {unknown}; known: {list(cls._fields)}")
        d = cls()._asdict()
        kw = {k: _coerce(f"{field}.{k}", val, d[k]) for k, val in v.items()}
        for k in ("bias_m", "jitter_m", "early_release"):
            if k in kw and any(x < 0 for x in kw[k]):
                raise ConfigError(f"{field}.{k}: values must be >= 0, got {kw[k]}")
        if "early_release" in kw and any(x > 1 for x in kw["early_release"]):
            raise ConfigError(f"{field}.early_release: probabilities must be <= 1, got {kw['early_release']}")
        return cls(**kw)

    return build


def to_jsonable(x):
    if dataclasses.is_dataclass(x):
        return {k: to_jsonable(v) for k, v in dataclasses.asdict(x).items()}
    if isinstance(x, Mapping):
        return {k: to_jsonable(v) for k, v in x.items()}
    if hasattr(x, "_asdict"):
        return {k: to_jsonable(v) for k, v in x._asdict().items()}
    if isinstance(x, (tuple, list)):
        return [to_jsonable(v) for v in x]
    if hasattr(x, "shape") and hasattr(x, "tolist"):
        v = x.tolist()
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v
    if isinstance(x, float) and not math.isfinite(x):
        return repr(x)
    return x if isinstance(x, (int, float, str, bool, type(None))) else repr(x)
