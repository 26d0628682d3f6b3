"""The paper's reproduction study in one resumable command per env (`python -m relayjax.study`).

    python -m relayjax.study --env hopper --out study/hopper --preset tiny --seeds 1  # CPU
    python -m relayjax.study --env hopper --out study/hopper                          # GPU

Stages, in order; each is skipped when its output exists, so a killed or budget-stopped run
continues where it stopped when the same command is run again:

  train      populations of every algorithm (`--algos`, `--seeds` each) and of STA (SAC with
             `--sta`), one `relayjax.train.train` call per method, into runs/<method>/. Equal
             env-step budgets per family: SAC / TD3 / STA (and the naive method) get
             `--steps-off-policy`, PPO / SA-PPO / ATLA-PPO `--steps-on-policy`. Defaults: the
             preset's own run lengths (`relayjax.agents` presets: off-policy = SAC's
             `total_steps`, on-policy = PPO's; Hopper: default 1M / 20M, cpu 50k / 1M, tiny
             800 / 2000). STA uses the paper's constants, or sources.SMALL_STA_ARGS with the
             tiny / cpu presets (a short run would otherwise never restart from its pool).
             `--preset-off-policy` / `--preset-on-policy` give a family another preset than
             `--preset` (e.g. `--preset-on-policy paper`: the paper's PPO shape, 16 envs, which
             learns Hopper in 1M steps where the GPU-sized shape stalls; its run lengths
             become the family's default budget). `--train-only off|on` trains one family and
             stops (exit 0, study.md partial): the paper's PPO runs faster on a CPU than on a
             GPU, so its runs can be trained there and carried to the GPU calls in a bundle.
             `--set-off-policy` / `--set-on-policy KEY=VALUE` change a family's configs (e.g.
             the on-policy iteration shape), the same for every run of the family that has
             the field, so the comparison within it stays fair (`sa_kappa` reaches SA-PPO
             only); they are checked before anything trains. Once a TD3, STA or naive run
             is trained its exported policies lose their critics (`CRITICS_UNREAD`: the
             study reads SAC's only, in Q detection), which keeps bundles small.
  matrix     `relayjax.relay_matrix.relay_matrix` into matrix/: every population is a stranger
             and a test agent, STA is test-only (paper sec. 3.3). Relay protocol: the paper's
             (M=200, T=1000, K=5, L=500), or with the tiny preset `TINY_PROTOCOL` (M=8, T=100,
             K=2, L=20; `--paper-protocol` / `--tiny-protocol` force either). The tiny protocol
             also keeps every state and every stranger (`keep_all_states`,
             `keep_bad_strangers`): agents of a few hundred steps fall over on their own
             states, and the point there is a pipeline that runs, not the paper's numbers.
  naive      SAC trained with `--init-states` = the state files that `matrix` wrote for N_a SAC
             strangers (`--naive-agents`, default all of them), into runs/naive/; then a second
             relay_matrix call into the same matrix/ (every cached pair is reused) adds it as a
             test-only agent.
  ordinary   `relayjax.evaluate` of every finished run's policies into ordinary/: E episodes
             per agent from d0 (`--ordinary-episodes`, default 100; 4 of 200 steps with the tiny
             preset; 0 skips the stage), the same starts for all.
  tables     Table 1 (matrix/matrix_failure.md, written by relay_matrix); table4.{md,csv}: SAC
             vs naive vs STA, ordinary return and failure rate (mean +- std over seeds of what
             the ordinary stage measured, or without it the exported policies' own last
             evaluation, 4-16 episodes) and the relay failure rate per stranger algorithm; Q
             detection of the SAC test agents (paper Table 2,
             `relayjax.analysis.q_detection.detect_from_matrix`) into q_detection/; t-SNE of the
             best two strangers of each algorithm (Figure 1, `relayjax.analysis.tsne`) into
             tsne/, coloured by agent and by the cached relay outcome of the best SAC and STA
             agents. Q detection and t-SNE are optional: a missing dependency or too few states
             is reported in study.md, not raised. With the ordinary stage, agents.{md,csv,png}:
             each test agent's own failure rate from d0 beside its relay failure rate, and claim
             2 again among the steady agents only (`STEADY_MAX_FAILURE`), since an agent that
             falls from d0 falls from strangers' states too.
  report     study.md: every table, the device, date, commands, wall time per stage (summed
             over calls), the paper's two claims with this run's numbers beside them, and
             the paper's Table 1 and Table 4 cell by cell beside ours (`relayjax.paper`).
             study.json keeps the stage times and the calls.

Budget (`--budget-s S`): before each stage (each training run, each relay_matrix call) the
study stops if the time used plus a conservative estimate of the stage's minimum (compile and a
first checkpoint) would pass S; inside a training run it stops just after an orbax checkpoint
(train.py's `callback`, checkpoints every few minutes), inside relay_matrix after a pair (its
cache). It then exits with code 3 ("budget reached; rerun the same command to continue").
With --bundle an off-policy run loses its replay buffer when it is split between calls, so it
starts only where the longest finished off-policy run of the study would still fit.

Jobs (`--jobs N`): the training runs that wait for nothing (every population and STA; the
naive method waits for the relay matrix's state files) train N at a time, each in its own
process, sharing the device. A vmapped SAC of 5 seeds is a chain of small kernels that leaves
a GPU mostly idle, so runs side by side can finish sooner than one after another; whether they
do on a given card is measured by `benchmarks/` (see RESULTS.md), not assumed. Each process
trains exactly as the study would alone (the same seeds and config, hence the same agents) and
stops at the same budget; the device memory is then allocated as needed
(XLA_PYTHON_CLIENT_PREALLOCATE=false unless set), not 75% up front per process. Progress is a
line per run every minute instead of bars. With --bundle, every run that a budget stops carries
its checkpoint into the bundle (about 21 MiB for Walker2d's 5-seed SAC without its buffers), so
N such runs make the bundle about N times larger.

Bundle (`--bundle FILE.tar.gz`): at the end, also after a budget stop, everything a later call
needs and that is small goes into FILE: run.json, summary.json, metrics, learning curves and
exported policies of every run; the latest orbax checkpoint of an unfinished run only (finished
runs need none); matrix/ (state files, cached pairs, tables); the tables, figures, study.md and
study.json. With `--bundle` the training checkpoints leave out the replay buffers and STA's
pool and history (they could not travel anyway: 0.5 GiB and 0.2 GiB for 5 Hopper seeds), so an
off-policy run resumed on a fresh machine refills its buffer before updating again, and STA
its pool before restarting from it. With `--bundle-part-mib M` the bundle goes on in further
parts beside FILE past M MiB compressed, e.g. hopper.1.tar.gz, hopper.2.tar.gz, each part marked
as one bundle's; `--bundle-max-parts N` and `--bundle-max-mib T` bound the whole (the compile
cache's entries are left out to keep within them; past them with the study's own files it
warns). No limit by default. `--from-bundle FILE.tar.gz` unpacks FILE and its parts into --out
first (files already there are kept; a missing FILE only gets a note, so the first call and
every later one can be the same command; a missing or foreign part is an error). FILE's parts
may follow it on the command line, so `--from-bundle bundle/hopper*.tar.gz` works too.

Running the study on a machine wiped between calls that allows only commands of a few minutes
and returns only a few files of limited size (e.g. 10-minute calls returning at most 8 files of
16 MiB, 64 MiB in all with the code and wheels that travel with each call): run, in a loop, the
same command

    python -m relayjax.study --env hopper --out study/hopper --budget-s 540 \\
        --from-bundle bundle/hopper.tar.gz --bundle $OUT/hopper.tar.gz \\
        --bundle-part-mib 14 --bundle-max-parts 7 --bundle-max-mib 44

and, between calls, put every returned $OUT/hopper*.tar.gz into bundle/ in the working tree
that the next call gets (untracked and not git-ignored, or committed), deleting parts that the
call did not return. Exit code 3: call again; 0: done (study/hopper/study.md is also inside the
bundle). Keep --budget-s a minute under the limit: packing the bundle and JAX's exit take some
seconds. `benchmarks/slim_wheels.py` makes the wheels that travel with each call smaller.

The package, one module per part: `config` (presets, families, the relay protocol and
`StudyConfig`, the one frozen config of a study), `pipeline` (`Study`: the stages),
`training` (how a method trains), `budget` (`Clock`), `bundle`, `paper_tables` (Table 4, the
paper's tables beside ours), `agents` (own falls vs relay falls), `claims` (the verdicts),
`figure1` (t-SNE), `report` (study.md), `stats` (means and their cells), `cli`.
"""

from relayjax.study.agents import STEADY_MAX_FAILURE, agent_rows, agents_markdown, relay_of
from relayjax.study.budget import (
    BUDGET_MESSAGE,
    EXIT_BUDGET,
    RESERVE_S,
    STAGE_ESTIMATE_S,
    BudgetReached,
    Clock,
)
from relayjax.study.bundle import (
    BundleLimits,
    bundle_head,
    bundle_members,
    bundle_part,
    bundle_paths,
    unpack_bundle,
    write_bundle,
)
from relayjax.study.claims import (
    VERDICTS,
    claim1_verdict,
    claim2_verdict,
    claim_numbers,
    claims_markdown,
    claims_text,
    steady_relay,
    training_cost,
)
from relayjax.study.cli import build_parser, config_from_args, main
from relayjax.study.config import (
    ALGOS,
    FAMILY_NAMES,
    LABELS,
    PRESETS,
    TINY_PROTOCOL,
    Method,
    StudyConfig,
    default_config,
    default_steps,
    family_overrides,
    family_presets,
    freeze_overrides,
    methods_of,
    parse_family_overrides,
    study_algos,
    study_protocol,
)
from relayjax.study.figure1 import best_strangers, tsne_from_matrix
from relayjax.study.paper_tables import (
    Table4,
    beside_paper_markdown,
    ordinary_from_evaluation,
    ordinary_stats,
    table4,
)
from relayjax.study.pipeline import Study, StudyResult
from relayjax.study.report import run_progress

__all__ = [
    "ALGOS",
    "BUDGET_MESSAGE",
    "BudgetReached",
    "BundleLimits",
    "Clock",
    "EXIT_BUDGET",
    "FAMILY_NAMES",
    "LABELS",
    "Method",
    "PRESETS",
    "RESERVE_S",
    "STAGE_ESTIMATE_S",
    "STEADY_MAX_FAILURE",
    "Study",
    "StudyConfig",
    "StudyResult",
    "TINY_PROTOCOL",
    "Table4",
    "VERDICTS",
    "agent_rows",
    "agents_markdown",
    "beside_paper_markdown",
    "best_strangers",
    "build_parser",
    "bundle_head",
    "bundle_members",
    "bundle_part",
    "bundle_paths",
    "claim1_verdict",
    "claim2_verdict",
    "claim_numbers",
    "claims_markdown",
    "claims_text",
    "config_from_args",
    "default_config",
    "default_steps",
    "family_overrides",
    "family_presets",
    "freeze_overrides",
    "main",
    "methods_of",
    "ordinary_from_evaluation",
    "ordinary_stats",
    "parse_family_overrides",
    "relay_of",
    "run_progress",
    "steady_relay",
    "study_algos",
    "study_protocol",
    "table4",
    "training_cost",
    "tsne_from_matrix",
    "unpack_bundle",
    "write_bundle",
]
