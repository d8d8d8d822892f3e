"""One Orbax CheckpointManager per workdir: train state + data-iterator state + config.

A checkpoint at step N holds the state *after* N steps and the loader state positioned at batch
N, so restoring it and continuing reproduces an uninterrupted run exactly.  Orbax finalises a
checkpoint by an atomic rename: a run killed while saving leaves the previous checkpoint intact.
"""

from __future__ import annotations

import json
import os

import orbax.checkpoint as ocp


BEST = "best"  # {workdir}/best: the best checkpoint by validation score (one step kept)


def manager(workdir: str, keep: int = 3, subdir: str = "checkpoints") -> ocp.CheckpointManager:
    """The manager of ``{workdir}/{subdir}`` keeping the ``keep`` newest checkpoints."""
    path = os.path.abspath(os.path.join(workdir, subdir))
    return ocp.CheckpointManager(
        path, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True))


def save(mngr: ocp.CheckpointManager, step: int, state, data_state: dict, config: dict,
         wait: bool = False) -> None:
    mngr.save(int(step), args=ocp.args.Composite(
        state=ocp.args.StandardSave(state),
        data=ocp.args.JsonSave(data_state),
        config=ocp.args.JsonSave(config)), force=True)
    if wait:
        mngr.wait_until_finished()


def restore(mngr: ocp.CheckpointManager, abstract_state, step: int | None = None):
    """(state, data_state, config) of ``step`` (default: the latest), or None without any."""
    step = mngr.latest_step() if step is None else step
    if step is None:
        return None
    r = mngr.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract_state),
        data=ocp.args.JsonRestore(),
        config=ocp.args.JsonRestore()))
    return r["state"], r["data"], r["config"]


def read_config(workdir: str, subdir: str = "checkpoints") -> dict | None:
    """The config JSON of the latest checkpoint of a workdir, without restoring arrays."""
    mngr = manager(workdir, subdir=subdir)
    step = mngr.latest_step()
    if step is None:
        return None
    path = os.path.join(workdir, subdir, str(step), "config", "metadata")
    if os.path.isfile(path):
        with open(path) as f:
            return json.load(f)
    return mngr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]
