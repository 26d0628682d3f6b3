"""`python -m relayjax.train`: train a population of agents (one jitted program over seeds).

    python -m relayjax.train --env hopper --algo sac --seeds 8
    python -m relayjax.train --env inverted_pendulum --algo td3 --preset cpu --out runs/pend
    python -m relayjax.train --resume runs/pend            # continue a killed run exactly

Generic over algorithms: everything algorithm-specific sits behind `relayjax.agents.get_agent`
(init / train_chunk / env_steps / export), and everything about where episodes restart behind
`relayjax.sources` (`add_source_args` / `SourceSpec` / `build_source`). `--seeds N` vmaps init
and train_chunk over a leading seed axis, so N agents (own keys, params, buffers, envs) train in
one program; on several devices the seed axis is sharded over them when they divide N
(relayjax.sharding).

A run directory holds
  run.json             what was asked for (env, algo, preset, resolved config, seeds, ...)
  metrics.jsonl        one row per seed per chunk: training stats, losses, evaluations (with
                       --eval-on-host on they play on the host CPU beside the training and
                       come as rows of their own, at the step their parameters are from:
                       relayjax.host_eval)
  tb/seed_<s>/         TensorBoard event files, one directory per seed
  checkpoints/         orbax checkpoints of the whole population state (every few minutes)
  policies/*.policy    one exported policy per seed (relayjax.checkpoint.load_policy)
  learning_curve.png   training and evaluation return per seed
  summary.json         final evaluation per seed and the policy paths

A run is described by one frozen `RunSpec` (made by `make_spec`, saved as run.json); the
Python entry points are `train_spec(spec, out)`, `resume(run_dir)` and `train(...)` (make_spec
and train_spec in one call), all returning the run directory, all played as `Runtime` says.

The package, one module per idea: `spec` (what a run is: RunSpec, run.json, --set overrides),
`population` (the compiled programs over seeds), `buffers` (what checkpoints keep of a state),
`logs` (metrics.jsonl, TensorBoard, reading them back), `loop` (train, resume and the run loop),
`export` (policies and summary.json) and `cli` (the command line).
"""

from relayjax.agents import get_agent
from relayjax.train.buffers import (
    BUFFERS_DIR,
    LEAN_ENVS,
    REPLAY_AUTO_LIMIT,
    buffer_nodes,
    buffers_payload,
    checkpoint_payload,
    from_payload,
    is_buffer,
    payload_template,
    replay_bytes,
    replay_in_checkpoints,
    with_buffers,
    with_sharding,
)
from relayjax.train.cli import (
    RESUME_APPLIES,
    RESUME_RUNTIME,
    build_parser,
    check_resume_flags,
    given_flags,
    main,
)
from relayjax.train.export import SUMMARY_FILE, export_run, is_finished
from relayjax.train.logs import (
    METRICS_FILE,
    MetricsLogger,
    chunk_rows,
    chunk_times,
    plot_learning_curve,
    read_metrics,
)
from relayjax.train.loop import Runtime, StopTraining, resume, train, train_once, train_spec
from relayjax.train.population import (
    Population,
    build_population,
    eval_program,
    host_eval_program,
    unstack,
)
from relayjax.train.spec import (
    REPLAY_MODES,
    RUN_FILE,
    SMALL_PRESETS,
    RunSpec,
    add_overrides_flag,
    check_checkpoint_minutes,
    check_on_nonfinite,
    config_from_dict,
    default_run_dir,
    jsonable,
    load_spec,
    make_spec,
    parse_overrides,
    resumed_spec,
    save_spec,
)

__all__ = [
    "BUFFERS_DIR",
    "LEAN_ENVS",
    "METRICS_FILE",
    "REPLAY_AUTO_LIMIT",
    "REPLAY_MODES",
    "RESUME_APPLIES",
    "RESUME_RUNTIME",
    "RUN_FILE",
    "SMALL_PRESETS",
    "SUMMARY_FILE",
    "MetricsLogger",
    "Population",
    "RunSpec",
    "Runtime",
    "StopTraining",
    "add_overrides_flag",
    "buffer_nodes",
    "buffers_payload",
    "build_parser",
    "build_population",
    "check_checkpoint_minutes",
    "check_on_nonfinite",
    "check_resume_flags",
    "checkpoint_payload",
    "chunk_rows",
    "chunk_times",
    "config_from_dict",
    "default_run_dir",
    "eval_program",
    "export_run",
    "from_payload",
    "get_agent",
    "given_flags",
    "host_eval_program",
    "is_buffer",
    "is_finished",
    "payload_template",
    "jsonable",
    "load_spec",
    "main",
    "make_spec",
    "parse_overrides",
    "plot_learning_curve",
    "read_metrics",
    "replay_bytes",
    "replay_in_checkpoints",
    "resume",
    "resumed_spec",
    "save_spec",
    "train",
    "train_once",
    "train_spec",
    "unstack",
    "with_buffers",
    "with_sharding",
]
