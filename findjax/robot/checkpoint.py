"""The robot run's checkpoints (``findjax robot --resume``), in ``out/checkpoints/`` (``findjax.io.checkpoint``:
atomic ``.npz`` files, no pickle).

- ``episode_{k:010d}.npz``, written after episode ``k`` is committed to the dataset and the audit: the
  environment side's state (curriculum, the task-sampling RNG, the policy key, the episode records, counters,
  the dataset's episode count) and the transitions episode ``k`` sent to the learner;
- ``learner_{k:010d}.npz``, every ``every`` episodes and on every clean stop: the learner's parameters and
  optimizer state, the replay (its filled rows), the learner's key and counters, and the transitions collected
  but not yet in the replay.

Resume: the newest readable episode file gives the environment side; the newest readable learner file the learner;
the transitions of the episodes after the learner file are queued again in order, so a finished episode is never
lost (updates since the learner file are redone, not data). The dataset is cut back to the episode file's count,
which repairs an episode committed to the dataset whose episode file was not yet written.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from findjax.io.checkpoint import CheckpointManager
from findjax.rl import replay as R

DIR = "checkpoints"


def _stack(rows) -> R.Transition | None:
    if not rows:
        return None
    return R.Transition(*(np.stack([np.asarray(r[i]) for r in rows]) for i in range(len(R.Transition._fields))))


def _unstack(batch) -> list[R.Transition]:
    if batch is None:
        return []
    n = int(np.asarray(batch[0]).shape[0])
    return [R.Transition(*(np.asarray(x[i]) for x in batch)) for i in range(n)]


def _trim_replay(rs: R.ReplayState) -> dict:
    import jax

    size = int(rs.size)
    data = jax.device_get(rs.data)
    return {"data": R.Transition(*(np.asarray(x[:size]) for x in data)), "ptr": int(rs.ptr), "size": size,
            "inserted": int(rs.inserted), "refused": int(rs.refused)}


def _untrim_replay(saved: dict, empty: R.ReplayState) -> R.ReplayState:
    import jax.numpy as jnp

    n = int(saved["size"])
    cap = int(empty.data[0].shape[0])
    if n > cap:
        raise ValueError(f"checkpointed replay holds {n} rows, more than this run's capacity {cap}")
    data = R.Transition(*(full.at[:n].set(jnp.asarray(part, full.dtype)) for full, part in
                          zip(empty.data, saved["data"])))
    i32 = jnp.int32
    return R.ReplayState(data, i32(saved["ptr"]), i32(n), i32(saved["inserted"]), i32(saved["refused"]))


class RobotCheckpoints:
    """Writes and reads a robot run's checkpoints under ``out/checkpoints`` (see the module doc)."""

    def __init__(self, out: str | os.PathLike, every: int = 1, keep_learner: int = 2):
        if every < 1:
            raise ValueError(f"checkpoint every must be >= 1 episode, got {every}")
        self.dir = Path(out) / DIR
        self.every = int(every)
        self.episodes = CheckpointManager(self.dir, keep=None, prefix="episode")
        self.learner = CheckpointManager(self.dir, keep=keep_learner, prefix="learner")

    # -- writing ----------------------------------------------------------------------------------------------
    def save_episode(self, episode: int, env_state: dict, transitions, meta: dict) -> Path:
        tree = {"env": env_state, "transitions": _stack(transitions)}
        return self.episodes.save(episode, tree, meta)

    def save_learner(self, episode: int, snap: dict) -> Path:
        """``snap``: :meth:`findjax.robot.learner.AsyncLoop.snapshot`. ``episode``: the last finished episode
        (-1: none). Older episode files that no kept learner file needs are removed."""
        tree = {"state": snap["state"], "replay": _trim_replay(snap["replay"]), "key": snap["key"],
                "pending": _stack(snap["pending"])}
        meta = {"episode": int(episode), "updates": int(snap["updates"]), "inserted": int(snap["inserted"]),
                "pending": len(snap["pending"])}
        p = self.learner.save(episode + 1, tree, meta)
        kept = self.learner.steps()
        if kept:
            oldest = kept[0] - 1  # episodes up to this one are inside every kept learner file
            for s in self.episodes.steps():
                if s < oldest:
                    self.episodes.path(s).unlink(missing_ok=True)
        return p

    # -- reading ----------------------------------------------------------------------------------------------
    def exists(self) -> bool:
        return self.dir.is_dir() and (bool(self.episodes.steps()) or bool(self.learner.steps()))

    def _learner_step(self, last_ep: int | None) -> int | None:
        step = self.learner.latest()
        if step is not None and last_ep is not None and step - 1 > last_ep:
            return None  # a learner file newer than every episode file cannot be matched to the records
        return step

    def restore_learner(self, learner_side) -> bool:
        """Restore ``learner_side`` (a :class:`~findjax.robot.learner.LearnerSide`) in place from the learner file
        :meth:`load` resumes from (the learner process's half of a resume); False when there is none."""
        step = self._learner_step(self.episodes.latest())
        if step is None:
            return False
        _restore_into(learner_side, self.learner.restore(step))
        return True

    def load(self, learner_side=None) -> dict | None:
        """Restore ``learner_side`` (a :class:`~findjax.robot.learner.LearnerSide`; None: leave the learner to
        :meth:`restore_learner` in its own process) in place from the newest learner file; returns ``{"env": ...,
        "meta": ..., "requeue": [transitions], "learner_episode": k}`` (``env`` None when no episode finished), or
        None when nothing was checkpointed."""
        last_ep = self.episodes.latest()
        env = meta = None
        if last_ep is not None:
            r = self.episodes.restore(last_ep)
            env, meta = r.tree["env"], r.meta
        requeue: list[R.Transition] = []
        learner_episode = -1
        step = self._learner_step(last_ep)
        if step is not None:
            r = self.learner.restore(step)
            if learner_side is not None:
                _restore_into(learner_side, r)
            learner_episode = int(r.meta["episode"])
            requeue += _unstack(r.tree["pending"])
        if last_ep is None and step is None:
            return None
        for s in self.episodes.steps():
            if learner_episode < s <= (last_ep if last_ep is not None else -1):
                requeue += _unstack(self.episodes.restore(s).tree["transitions"])
        return {"env": env, "meta": meta or {}, "requeue": requeue, "learner_episode": learner_episode}


def _restore_into(learner_side, r) -> None:
    import jax

    like = {"state": learner_side.state, "key": learner_side._key}
    learner_side.state = jax.tree_util.tree_map(
        lambda ref, v: jax.numpy.asarray(v, ref.dtype) if hasattr(ref, "dtype") else v,
        like["state"], _rebuild(like["state"], r.tree["state"]))
    learner_side._key = jax.numpy.asarray(r.tree["key"], like["key"].dtype)
    learner_side.online = _untrim_replay(r.tree["replay"], learner_side.online)
    learner_side.updates, learner_side.inserted = int(r.meta["updates"]), int(r.meta["inserted"])


def _rebuild(like: Any, tree: Any) -> Any:
    """``tree`` (restored without a template: namedtuples made on the fly) in ``like``'s pytree structure."""
    import jax

    leaves = jax.tree_util.tree_leaves(tree)
    treedef = jax.tree_util.tree_structure(like)
    if len(leaves) != treedef.num_leaves:
        raise ValueError(f"checkpointed learner state has {len(leaves)} leaves, this learner {treedef.num_leaves}: "
                         "resume with the run's own learner settings")
    for ref, v in zip(jax.tree_util.tree_leaves(like), leaves):
        if tuple(np.shape(ref)) != tuple(np.shape(v)):
            raise ValueError(f"checkpointed learner state has a leaf of shape {np.shape(v)} where this learner's is "
                             f"{np.shape(ref)}: resume with the run's own learner settings")
    return jax.tree_util.tree_unflatten(treedef, leaves)
