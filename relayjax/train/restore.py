"""A resumed run's state: the newest intact checkpoint of its population, with its buffers
when they were kept (in the checkpoint or beside it, --checkpoint-replay local)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from relayjax import checkpoint
from relayjax.train.buffers import (
    BUFFERS_DIR,
    buffers_payload,
    from_payload,
    payload_template,
    with_buffers,
    with_sharding,
)
from relayjax.train.population import Population
from relayjax.train.spec import RunSpec, load_spec


def restore_checkpoint(
    run_dir: Path,
    spec: RunSpec,
    pop: Population,
    abstract: Any,
    save_replay: bool,
    ckpt: checkpoint.TrainCheckpointer,
    bufs: checkpoint.TrainCheckpointer | None,
    progress: bool,
) -> tuple[Any, dict[str, Any], bool]:
    """The state and info of the newest intact checkpoint of a run being resumed, and whether
    its buffers came back with it, after the checks that it may go on to `spec.steps`. A
    damaged newer one is reported, with what is played again, and moved aside (to
    checkpoints.damaged/); nothing else is written."""

    def template(step: int) -> Any:  # lean envs or whole, as the checkpoint's info says
        info = ckpt.read_info(step)
        return with_sharding(payload_template(abstract, save_replay, info), pop.sharding)

    payload, info, step, damaged = ckpt.restore_intact(template)
    done = min(int(x) for x in info.get("env_steps", [0]))
    # a run goes past its steps by up to a chunk; one checkpointed after its last chunk but
    # not yet exported (stopped there) resumes to its own steps and only exports
    if spec.steps < done and spec.steps != load_spec(run_dir).steps:
        raise ValueError(
            f"--steps {spec.steps} is fewer than the {done} env steps per seed that {run_dir} "
            "has done; give at least that many"
        )
    state = from_payload(abstract, payload, pop.sharding)
    if damaged:
        moved = ckpt.set_aside(step)
        print(
            f"warning: {'; '.join(damaged)}; resuming from checkpoint {step} ({done} env steps "
            f"per seed), the chunks after it are trained again; the damaged ones are in "
            f"{moved[0].parent}",
            file=sys.stderr,
        )
    token = info.get("buffers_token")
    if bufs is not None and token and bufs.latest_step() == step:
        b_template = with_sharding(buffers_payload(abstract), pop.sharding)
        try:
            b_payload, b_info = bufs.restore(b_template)
        except Exception as e:  # noqa: BLE001 - a damaged buffer file: refill, as elsewhere
            print(
                f"warning: the buffers in {BUFFERS_DIR}/ are damaged ({checkpoint.one_line(e)}); "
                "the resumed run refills them",
                file=sys.stderr,
            )
            b_info = {}
        if b_info.get("token") == token:  # saved with this very checkpoint
            state = with_buffers(state, abstract, b_payload, pop.sharding)
            if progress:
                print(f"note: resumed with the buffers kept in {BUFFERS_DIR}/", file=sys.stderr)
            return state, info, True
    return state, info, False
