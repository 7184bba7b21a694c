"""Every check that can refuse a run, in one read-only pass that yields a :class:`RunPlan`.

Nothing here writes a file, binds a port or starts a process. The services a run uses (Redis,
a Ray cluster) are checked by :func:`apex_pong.api.plan_run` after this pass, last since joining
a cluster is the one check that starts something. The run lifecycle
(:mod:`apex_pong.run.lifecycle`) acts on the plan: it takes the run's lock, then writes.

A run's identity: a new run gets a random id, kept in ``config.toml``'s ``[identity]`` table
and in every checkpoint with a hash of the settings that define its network and its game
(:func:`identity_settings`). A resume is refused when the checkpoint names another run, when
its network or game differs from the run's settings, when ``config.toml`` lacks a setting the
checkpoint was made with (never filled in with today's default), or when the budget is spent.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from apex_pong.config import TrainConfig, config_from_dict, resolve_config

__all__ = [
    "IDENTITY_TABLE",
    "NETWORK_SETTINGS",
    "RunPlan",
    "check_identity",
    "identity_settings",
    "plan_run",
    "settings_hash",
]

# Settings that shape the network: a resumed run keeps them (its checkpoint holds that network).
NETWORK_SETTINGS = ("algo", "obs", "hidden", "dueling", "frame_stack", "noisy_sigma0")
# R2D2's network and sequences (its replay holds sequences of burn_in + unroll steps): part of an
# r2d2 run's identity only, so the identities of DQN runs (and their hashes) stay as they were.
R2D2_SETTINGS = ("noisy", "lstm_size", "burn_in", "unroll", "period")
IDENTITY_TABLE = "identity"


@dataclass
class RunPlan:
    """A run that passed every check: what the lifecycle needs to open it.

    ``resume`` is the checkpoint payload of a resumed run (None for a new one); ``records`` the
    record tables of ``config.toml``; ``init_source`` the checked fine-tuning source (a new run
    with ``init_from``); ``checkpoint_mtime`` the resumed checkpoint's modification time when
    it was checked (the lifecycle refuses it if it changed before the lock was taken)."""

    cfg: TrainConfig
    path: Path
    resume: dict[str, Any] | None = None
    records: dict[str, dict[str, Any]] = field(default_factory=dict)
    init_source: Any = None
    checkpoint_mtime: int | None = None

    @property
    def run_id(self) -> str | None:
        return self.records.get(IDENTITY_TABLE, {}).get("id")


def identity_settings(cfg: TrainConfig) -> dict[str, Any]:
    """What defines a run's network and game: the network settings and the env's arguments."""
    values = {name: getattr(cfg, name) for name in NETWORK_SETTINGS}
    if cfg.algo == "r2d2":
        values.update({name: getattr(cfg, name) for name in R2D2_SETTINGS})
    values.update({f"env.{k}": v for k, v in cfg.env_kwargs().items()})
    return json.loads(json.dumps(values, sort_keys=True, default=str))  # lists, not tuples


def settings_hash(cfg: TrainConfig) -> str:
    text = json.dumps(identity_settings(cfg), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def check_identity(cfg: TrainConfig, payload: dict[str, Any], run_id: str | None, where: Path) -> None:
    """ValueError unless ``payload`` (a checkpoint) belongs to run ``run_id`` with ``cfg``'s
    network and game. A checkpoint of a version without identities is held to its settings."""
    ident = payload.get("identity")
    if ident is None and run_id is not None:
        raise ValueError(
            f"checkpoint {str(where)!r} names no run, but the folder is run {run_id}; allowed: "
            "the checkpoint this run wrote (a checkpoint copied in from elsewhere is refused)"
        )
    if ident is not None and ident.get("run_id") != run_id:
        raise ValueError(
            f"checkpoint {str(where)!r} belongs to run {ident.get('run_id')}, not to this folder's run "
            f"{run_id}; allowed: the checkpoint this run wrote (start a new run with --init-from to "
            "train on from another run's weights)"
        )
    saved = config_from_dict(_known(dict(payload["config"])))
    mine, theirs = identity_settings(cfg), identity_settings(saved)
    differ = [k for k in mine if mine[k] != theirs.get(k)]
    if not differ and ident is not None and ident.get("settings_hash") not in (None, settings_hash(cfg)):
        differ = ["(the settings hash)"]
    if differ:
        shown = "; ".join(f"{k.removeprefix('env.')}={mine.get(k)!r} (the checkpoint's: {theirs.get(k)!r})"
                          for k in differ[:3])  # fmt: skip
        raise ValueError(
            f"run {str(where)!r}: {shown}; allowed: the run's own network and game (they cannot change on "
            "--resume; start a new run, or --init-from this one to fine-tune on another game)"
        )


def _known(values: dict[str, Any]) -> dict[str, Any]:
    from apex_pong.config import FIELD_NAMES

    return {k: v for k, v in values.items() if k in FIELD_NAMES}


def _check_complete(settings: dict[str, Any], payload: dict[str, Any], config_path: Path) -> None:
    """config.toml must hold every setting the checkpoint was made with."""
    from apex_pong.config import legacy_settings

    saved = _known(legacy_settings(dict(payload["config"])))
    missing = sorted(set(saved) - set(legacy_settings(dict(settings))))
    if missing:
        shown = ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else "")
        raise ValueError(
            f"{str(config_path)!r} lacks {len(missing)} setting(s) the run was made with ({shown}); "
            "allowed: the run's complete config.toml (a setting is never filled in with today's default "
            "on --resume: restore the file, or start a new run)"
        )


def plan_run(
    cfg: TrainConfig | None = None,
    *,
    config_file: str | Path | None = None,
    resume: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> RunPlan:
    """Check everything about a run and return its plan; ValueError names what is refused.

    ``cfg`` (or the defaults) < ``config_file`` < ``overrides``. With ``resume`` the run's saved
    settings replace ``cfg`` and ``config_file`` (only ``overrides`` change them).
    """
    from apex_pong.run.rundir import RunDir

    overrides = dict(overrides or {})
    if resume is not None:
        if config_file is not None:
            raise ValueError("resume and config_file cannot be combined: a resumed run keeps its settings")
        run, settings, payload = RunDir.read_for_resume(resume)
        _check_complete(settings, payload, run.config_path)
        base = config_from_dict(settings)
        cfg = config_from_dict(overrides, base).validate()
        cfg.run_dir = str(run.path)
        check_identity(cfg, payload, run.records.get(IDENTITY_TABLE, {}).get("id"), run.path)
        _check_network(cfg, payload, run.path)
        done = int(payload["counters"].get("env_steps", 0))
        if cfg.env_steps <= done:
            raise ValueError(
                f"run {str(run.path)!r} is already at its budget ({done} of env_steps={cfg.env_steps}); "
                f"allowed: --env-steps larger than {done} to continue it"
            )
        records = dict(run.records)
        # A run made by a version without identities gets one now: its next checkpoints name it.
        records.setdefault(IDENTITY_TABLE, {"id": uuid.uuid4().hex})
        plan = RunPlan(
            cfg, run.path, resume=payload, records=records,
            checkpoint_mtime=run.checkpoint_path.stat().st_mtime_ns,
        )  # fmt: skip
    else:
        if cfg is None:
            cfg = resolve_config(config_file, overrides)
        else:
            if config_file is not None:
                raise ValueError("pass either a TrainConfig or a config_file, not both")
            cfg = config_from_dict(overrides, dataclasses.replace(cfg)).validate()
        path = RunDir.check_new(cfg)
        cfg.run_dir = str(path)
        plan = RunPlan(cfg, path, records={IDENTITY_TABLE: {"id": uuid.uuid4().hex}})
    _check_machine(plan.cfg)
    if plan.cfg.init_from is not None and plan.resume is None:
        from apex_pong.run.init_from import RECORD_TABLE, resolve_init_from

        source = resolve_init_from(plan.cfg)
        plan.cfg.init_from = str(source.path)
        plan.records[RECORD_TABLE] = source.record
        plan.init_source = source
    return plan


def _check_network(cfg: TrainConfig, payload: dict[str, Any], where: Path) -> None:
    """The checkpoint's learner holds the network ``cfg`` builds (its recorded shapes)."""
    from apex_pong.agents.build import network_kwargs, network_spec

    recorded = payload["learner"].get("network")
    if not isinstance(recorded, dict):
        return  # an older checkpoint: its weights are checked when they are loaded
    mine = network_kwargs(cfg, *network_spec(cfg))
    differ = [k for k in mine if k in recorded and list(_aslist(recorded[k])) != list(_aslist(mine[k]))]
    if differ:
        k = differ[0]
        raise ValueError(
            f"checkpoint in {str(where)!r} holds another network: {k} {recorded[k]!r} there, {mine[k]!r} in "
            "the run's settings; allowed: the settings the checkpoint was trained with"
        )


def _aslist(value: Any) -> list[Any]:
    return list(value) if isinstance(value, (list, tuple)) else [value]


def _check_machine(cfg: TrainConfig) -> None:
    """What this machine must have for ``cfg``: the device, the CPUs, the memory."""
    from apex_pong.run import checks

    checks.check_device(cfg)
    checks.check_precision(cfg)
    checks.check_actors(cfg)
    checks.check_memory(cfg)
