"""Analysis tools (Q detection, t-SNE, ablation tables, plots) on hand-made Hopper agents.

The agents are tests/relay_helpers.py's (stand, stand with other gains, zero action, fall), each
given a small random twin-Q critic; the relay protocol, the chunk size (16) and the stack of 4
agents are test_relay.py's, so that the MJX programs compiled here are the ones the relay tests
use too (one compilation per program in a pytest session).
"""

import csv
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import relay_helpers as H

from relayjax import checkpoint, networks, relay, relay_matrix, train
from relayjax.analysis import ablations, plots, tsne
from relayjax.analysis import q_detection as qd
from relayjax.relay import Protocol

PROTO = Protocol(
    episodes=4,
    horizon=60,
    eta=0.5,
    states_per_episode=2,
    length=20,
    lengths=(5, 10, 20),
    thresholds=(10.0, 15.0, 19.0),
)
CHUNK = 16


def with_critic(policy, seed):
    net = networks.critic_network("twin_q", (8,), "relu")
    critic = net.init(jax.random.PRNGKey(seed), jnp.zeros((H.OBS,)), jnp.zeros((H.ACT,)))
    meta = dict(policy.meta, critic_kind="twin_q", critic_hidden=[8], critic_activation="relu")
    return dataclasses.replace(policy, meta=meta, critic=critic)


@pytest.fixture(scope="module")
def agents():
    pols = [H.stand(), H.stand("sac", 1, kp=4.0), H.zero(), H.fall()]
    return [with_critic(p, i) for i, p in enumerate(pols)]


@pytest.fixture(scope="module")
def matrix_dir(tmp_path_factory, agents):
    """A relay_matrix run over the four agents: its state files are the fixture `state_sets`."""
    d = tmp_path_factory.mktemp("matrix")
    files = [str(checkpoint.save_policy(d / "agents" / p.name, p)) for p in agents]
    relay_matrix.relay_matrix(files, d / "out", PROTO, progress=False, log=lambda m: None)
    return d / "out", files


@pytest.fixture(scope="module")
def state_sets(matrix_dir, agents):
    sets = {
        s.meta["agent"]: s for s in map(relay.load_states, (matrix_dir[0] / "states").glob("*"))
    }
    return [sets[a.name] for a in agents]


@pytest.fixture(scope="module")
def detection(hopper, agents, state_sets):
    return qd.detect(agents, state_sets, PROTO, env=hopper, chunk=CHUNK)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# --------------------------------------------------------------------------------------------
# Q detection


def test_roc_auc_hand_made():
    q = np.array([1.0, 2.0, 3.0, 10.0, 11.0, 12.0])
    failed = np.array([True, True, True, False, False, False])
    assert qd.roc_auc(q, failed) == 1.0  # Q perfectly separates: every failure has lower Q
    assert qd.roc_auc(q, ~failed) == 0.0  # the opposite: Q is higher on failures
    assert qd.roc_auc(np.ones(6), failed) == 0.5  # ties count half
    # one of four (failed, passed) orderings wrong: (2.5 failed) > (2.0 passed)
    assert qd.roc_auc(np.array([1.0, 2.5, 2.0, 3.0]), np.array([1, 1, 0, 0], bool)) == 0.75
    assert np.isnan(qd.roc_auc(q, np.zeros(6, bool)))  # undefined without failures
    assert np.isnan(qd.roc_auc(np.zeros(0), np.zeros(0, bool)))
    with pytest.raises(ValueError, match="one shape"):
        qd.roc_auc(q, failed[:3])


def test_q_values_is_min_of_twin_q(agents):
    pol = agents[0]
    obs = np.asarray(jax.random.normal(jax.random.PRNGKey(3), (5, H.OBS)))  # 5 rows: padded to 8
    got = qd.q_values(pol, obs)
    net = networks.critic_network("twin_q", (8,), "relu")
    act = checkpoint.act_fn(pol.meta)(pol.params, None, jnp.asarray(obs))
    want = np.min(np.asarray(net.apply(pol.critic, jnp.asarray(obs), act)), -1)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="has no critic"):
        qd.q_values(H.stand(), obs)
    with pytest.raises(ValueError, match=r"obs must be \[N, 11\]"):
        qd.q_values(pol, obs[:, :5])


def test_detect_pairs_match_relay_and_critic(agents, state_sets, detection):
    names = [a.name for a in agents]
    # every stranger with states x every other test agent (fall has no controllable state)
    with_states = [s for s in state_sets if len(s.test_indices(PROTO))]
    assert len(detection.pairs) == len(with_states) * (len(agents) - 1)
    for p in detection.pairs:
        assert p.stranger != p.test
        st = next(s for s in state_sets if s.meta["agent"] == p.stranger)
        np.testing.assert_array_equal(p.state_index, st.test_indices(PROTO))
        np.testing.assert_array_equal(p.ref_return, st.reference.ret[p.state_index])
        test = agents[names.index(p.test)]
        obs = np.asarray(st.snapshots.obs)[p.state_index]
        np.testing.assert_allclose(p.value, qd.q_values(test, obs), rtol=1e-6)
        assert p.failed.shape == p.test_return.shape == p.value.shape == (len(p),)
        if p.test == "td3_fall0":  # constant action -1: falls within a few steps, from anywhere
            assert p.failed.all()
            assert np.all(p.test_return < p.ref_return)
    # own states: each agent's own state set (fall: none)
    own = {o.test: o for o in detection.own}
    assert set(own) == set(names)
    for s in state_sets:
        assert own[s.meta["agent"]].value.shape == (len(s),)


def test_detection_table_rows_and_files(tmp_path, detection):
    tab = detection.table()
    keys = {(p.test_group, p.stranger_group) for p in detection.pairs}
    assert [(r["test_group"], r["stranger_group"]) for r in tab.rows] == sorted(
        keys, key=[(p.test_group, p.stranger_group) for p in detection.pairs].index
    )
    for r in tab.rows:
        ps = [
            p
            for p in detection.pairs
            if (p.test_group, p.stranger_group) == (r["test_group"], r["stranger_group"])
        ]
        failed = np.concatenate([p.failed for p in ps])
        value = np.concatenate([p.value for p in ps])
        assert r["n_fail"] + r["n_pass"] == r["n_states"] == failed.size
        assert r["n_fail"] == failed.sum()
        if r["n_fail"]:
            assert r["fail_value_mean"] == pytest.approx(value[failed].mean(), rel=1e-5)
        if r["n_pass"]:
            assert r["pass_value_mean"] == pytest.approx(value[~failed].mean(), rel=1e-5)
    # the fall agent fails every state: its rows have no passed states and no AUC
    fall_rows = [r for r in tab.rows if r["test_group"] == "td3"]
    assert fall_rows and all(r["n_fail"] > 0 for r in fall_rows)
    paths = detection.write(tmp_path)
    md = paths["md"].read_text().strip().splitlines()
    assert len(md) == 4 + len(tab.rows)  # title, blank line, header, separator, rows
    assert len(read_csv(paths["csv"])) == len(tab.rows)
    assert len(read_csv(paths["pairs"])) == len(detection.pairs)
    assert len(read_csv(paths["states"])) == sum(len(p) for p in detection.pairs)
    assert r"\begin{tabular}" in paths["tex"].read_text()
    assert plots.check_png(paths["hist"])[0] > 100


def test_detect_from_matrix_reuses_the_relay_results(matrix_dir, detection):
    out, files = matrix_dir
    data = qd.detect_from_matrix(out, generate_own=False)
    by_key = {(p.stranger, p.test): p for p in detection.pairs}
    assert {(p.stranger, p.test) for p in data.pairs} == set(by_key)
    for p in data.pairs:
        q = by_key[(p.stranger, p.test)]
        # same states, same compiled relay program on the CPU: the same outcomes; the critic's
        # values and the returns to float32 rounding (the two paths batch the states differently,
        # and XLA's CPU code rounds a dot product or a reward an ulp apart at another batch size)
        np.testing.assert_array_equal(p.state_index, q.state_index)
        np.testing.assert_array_equal(p.failed, q.failed)
        np.testing.assert_allclose(p.value, q.value, rtol=1e-5)
        np.testing.assert_allclose(p.test_return, q.test_return, rtol=1e-5)
    # only the sac agents, chosen by file and by group
    sac = qd.detect_from_matrix(out, tests=[files[0]], generate_own=False)
    assert {p.test for p in sac.pairs} == {"sac_stand0"}
    assert {p.test_group for p in qd.detect_from_matrix(out, test_groups=["sac"]).pairs} == {"sac"}
    with pytest.raises(ValueError, match="no test agent with a critic"):
        qd.detect_from_matrix(out, test_groups=["ppo"])
    with pytest.raises(FileNotFoundError, match="not a relay_matrix output"):
        qd.detect_from_matrix(out / "states")


def test_q_detection_cli(matrix_dir, tmp_path, capsys):
    out, _ = matrix_dir
    assert qd.main([str(out), "--out", str(tmp_path / "qd"), "--test-groups", "sac"]) == 0
    assert "Fail: Q(s, pi(s))" in capsys.readouterr().out
    assert plots.check_png(tmp_path / "qd" / "q_hist.png")
    assert qd.main([str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    assert "not a relay_matrix output directory" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# Failure-definition tables and the ablation runner


def test_failure_definition_tables(matrix_dir, tmp_path):
    out, _ = matrix_dir
    tables = ablations.failure_definition_tables(out, ("sac", "td3"), tmp_path)
    pairs = [p for p in read_csv(out / "pairs.csv") if p["self"] != "True"]
    lt = tables["L"]
    assert lt.cols == [f"{g}_L={ell}" for g in ("SAC", "TD3") for ell in (20, 10, 5)]
    for i, row in enumerate(lt.rows):
        mine = [p for p in pairs if p["stranger_group"] == row and p["test_group"] == "sac"]
        want = np.mean([float(p["failure_L5"]) for p in mine])
        assert lt.mean[i, 2] == pytest.approx(want)
        # failing within 5 steps implies failing within 10 and 20
        assert lt.mean[i, 0] >= lt.mean[i, 1] >= lt.mean[i, 2]
    tt = tables["thr"]
    assert tt.cols[:4] == ["SAC_Mujoco", "SAC_<10", "SAC_<15", "SAC_<19"]
    for i in range(len(tt.rows)):
        assert tt.mean[i, 1] <= tt.mean[i, 2] <= tt.mean[i, 3]  # a higher bar fails more
    for name in ("L", "thr"):
        assert len(read_csv(tmp_path / f"table_{name}.csv")) == len(tables[name].rows)
        assert plots.check_png(tmp_path / f"bars_{name}.png")
    with pytest.raises(ValueError, match=r"test group\(s\) \['ppo'\] not in"):
        ablations.failure_definition_tables(out, ("ppo",), tmp_path)
    assert ablations.main(["failure", "--matrix", str(out), "--out", str(tmp_path / "cli")]) == 0
    assert (tmp_path / "cli" / "table_thr.md").is_file()
    assert ablations.main(["failure", "--out", str(tmp_path)]) == 2  # no --matrix


def test_variants_carry_the_ablated_flags():
    nc = ablations.variants_of("n_c", None, 1000)
    assert [v.label for v in nc] == ["STA_N_c=1", "STA_N_c=2", "STA_N_c=5"]
    assert dict(nc[2].source_args) == {"sta": True, "sta_candidates": 5}
    rep = ablations.variants_of("replay", None, 1234)
    assert dict(rep[0].overrides) == {"buffer_size": 1234} and rep[1].label == "STA"
    lr = ablations.variants_of("l_r", [50, 100], 1000)
    assert [dict(v.source_args)["pool_steps"] for v in lr] == [50, 100]
    assert all(v.needs_pretrained for v in lr)
    assert dict(ablations.variants_of("score", None, 1)[0].source_args)["sta_score"] == "avg"
    with pytest.raises(ValueError, match="unknown ablation 'nope'"):
        ablations.variants_of("nope", None, 1)


def test_run_ablation_trains_each_column_and_tabulates(matrix_dir, tmp_path):
    """The runner with a stand-in trainer that exports hand-made policies (no learning): checks
    the flags each column is trained with, the table it builds from the real relay runs, and
    that a second call trains nothing again."""
    _, stranger_files = matrix_dir
    calls = []

    def fake_train(spec, out, progress=False, tensorboard=False):
        algo, seed = spec.algo, spec.seed
        calls.append(dict(out=out, algo=algo, source_args=spec.source.given(), seed=seed))
        kp = 5.0 + 0.5 * len(calls)
        for i in range(spec.seeds):
            pol = H.stand(algo, seed + i, kp=kp)
            pol.meta["source"] = "STASource" if spec.source.sta else "D0Source"
            checkpoint.save_policy(out / "policies" / f"{algo}_s{seed + i}", with_critic(pol, i))
        (out / "summary.json").write_text("[]")
        return out

    kw = dict(
        values=(1, 2),
        strangers=stranger_files,
        seeds=1,
        steps=100,
        protocol=PROTO,
        agents_per_call=4,
        train_fn=fake_train,
        log=lambda m: None,
    )
    res = ablations.run_ablation("n_c", tmp_path, **kw)
    assert [c["out"].name for c in calls] == ["SAC", "STA_N_c_1", "STA_N_c_2"]
    assert calls[0]["source_args"] == {}
    for c, n_c in zip(calls[1:], (1, 2), strict=True):
        assert c["source_args"] == {"sta": True, "sta_candidates": n_c, **ablations.SMALL_STA_ARGS}
    tab = res.table
    assert tab.cols == ["SAC", "STA_N_c=1", "STA_N_c=2"]
    pairs = read_csv(res.matrix_dir / "pairs.csv")
    for i, row in enumerate(tab.rows):
        for j, col in enumerate(tab.cols):
            run = res.variant_dirs[col].resolve()
            mine = [
                float(p["failure_rate"])
                for p in pairs
                if p["stranger_group"] == row
                and p["self"] != "True"
                and run in Path(p["test_file"]).resolve().parents
            ]
            assert tab.n[i, j] == len(mine) > 0
            assert tab.mean[i, j] == pytest.approx(np.mean(mine))
    assert plots.check_png(res.paths["bars"])
    md = res.paths["md"].read_text()
    assert "STA_N_c=2" in md and len(md.strip().splitlines()) == 4 + len(tab.rows)
    again = ablations.run_ablation("n_c", tmp_path, **kw)
    assert len(calls) == 3  # every column finished: nothing trained twice
    np.testing.assert_array_equal(again.table.mean, tab.mean)


# --------------------------------------------------------------------------------------------
# t-SNE


def _clusters(seed=0, n=40, d=11):
    rng = np.random.default_rng(seed)
    centers = rng.normal(0, 6, (3, d))
    x = np.concatenate([c + rng.normal(0, 1, (n, d)) for c in centers])
    return x, np.repeat(np.arange(3), n)


def _knn_accuracy(xy, labels, k=5):
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    nn = np.argsort(d, 1)[:, :k]
    votes = labels[nn]
    pred = np.array([np.bincount(v, minlength=3).argmax() for v in votes])
    return np.mean(pred == labels)


@pytest.mark.parametrize("backend", ["opentsne", "sklearn"])
def test_embed_separates_clusters_reproducibly(backend):
    if backend == "opentsne" and not tsne.have_opentsne():
        pytest.skip("openTSNE not installed")
    x, labels = _clusters()
    kw = dict(seed=1, pca_dim=5, perplexity=15, backend=backend, iterations=250)
    xy, info = tsne.embed(x, **kw)
    assert xy.shape == (120, 2) and info["backend"] == backend and info["pca_dim"] == 5
    assert _knn_accuracy(xy, labels) >= 0.95
    xy2, _ = tsne.embed(x, **kw)
    np.testing.assert_array_equal(xy, xy2)  # fixed seed, same map
    with pytest.raises(ValueError, match="non-finite"):
        tsne.embed(np.where(np.eye(120, 11) > 0, np.nan, x), backend=backend)


def test_tsne_figures_on_tiny_states(tmp_path, hopper, agents, state_sets):
    pool = {k: np.asarray(v) for k, v in state_sets[0].snapshots.to_numpy().items()}
    paths = tsne.tsne_figures(
        state_sets, tmp_path, tests=agents, sta_pool=pool, chunk=CHUNK, perplexity=5
    )
    for key in ("agents", "sta_pool", *(f"relay_{a.name}" for a in agents)):
        h, w = plots.check_png(paths[key])
        assert h > 100 and w > 100
    rows = read_csv(paths["points"])
    assert len(rows) == sum(len(s) for s in state_sets)
    # the fall agent fails wherever it takes over; outcomes agree with a direct relay run
    assert all(r["failed_td3_fall0"] == "1" for r in rows)
    s = state_sets[0]
    direct = relay.relay_evaluate(
        agents, s.snapshots, PROTO.length, env=hopper, checkpoints=PROTO.checkpoints, chunk=CHUNK
    ).failed()
    mine = [r for r in rows if r["group"] == s.meta["agent"]]
    for j, a in enumerate(agents):
        got = [int(r[f"failed_{a.name}"]) for r in sorted(mine, key=lambda r: int(r["row"]))]
        np.testing.assert_array_equal(got, direct[j].astype(int))


def test_tsne_cli(matrix_dir, tmp_path, capsys):
    files = [str(f) for f in sorted((matrix_dir[0] / "states").glob("*.npz"))]
    argv = ["--states", *files, "--out", str(tmp_path), "--perplexity", "3", "--backend", "sklearn"]
    assert tsne.main(argv) == 0
    assert plots.check_png(tmp_path / "tsne_agents.png")
    n = sum(len(relay.load_states(f)) for f in files)
    assert len(read_csv(tmp_path / "tsne_points.csv")) == n
    assert tsne.main(["--states", str(tmp_path / "nope.npz"), "--out", str(tmp_path)]) == 2
    assert "no state file" in capsys.readouterr().err


def test_state_map_groups_and_pool(state_sets):
    pool = {"obs": np.random.default_rng(0).normal(size=(7, H.OBS)).astype(np.float32)}
    smap = tsne.state_map(state_sets, extra={"pool": pool}, perplexity=5, max_per_group=3)
    assert smap.names[-1] == "pool" and smap.sources[-1] is None
    counts = np.bincount(smap.group, minlength=len(smap.names))
    assert list(counts) == [min(3, len(s)) for s in state_sets] + [3]
    assert smap.agent_mask().sum() == counts[:-1].sum()
    with pytest.raises(ValueError, match="unknown feature kind"):
        tsne.features(pool, "pixels")


def test_plots_helpers(tmp_path):
    p = plots.grouped_bars(
        ["a", "b"], ["x", "y", "z"], np.ones((2, 3)), np.zeros((2, 3)), tmp_path / "b.png"
    )
    assert plots.check_png(p)
    with pytest.raises(ValueError, match="mean/std must be"):
        plots.grouped_bars(["a"], ["x"], np.ones((2, 2)), np.ones((2, 2)), tmp_path / "c.png")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(ValueError, match="missing or empty"):
        plots.check_png(tmp_path / "empty.png")
    h = plots.histograms({"p": {"a": np.arange(5.0), "b": np.zeros(0)}}, tmp_path / "h.png")
    assert plots.check_png(h)
    assert json.dumps(train.jsonable({"x": float("nan"), 1: (2,)})) == '{"x": null, "1": [2]}'
