"""learning.train_group: networks trained as one vmapped group (the policies of three
action spaces, networks of several datasets) take learning.train's updates, save run
directories of their own and resume."""

from dataclasses import replace

import jax
import numpy as np
import pytest
from test_train import TINY, synthetic

from learning import train as T
from learning.train_group import train_group

SPACES = ("torque", "structured", "pd")


@pytest.fixture(scope="module")
def data():
    return synthetic()


@pytest.fixture(scope="module")
def configs():
    return [replace(TINY, action_space=s, epochs=2, lr=1e-3, input_noise=0.1) for s in SPACES]


def _leaf_diffs(a, b):
    return {jax.tree_util.keystr(p): float(np.abs(np.asarray(x) - np.asarray(y)).max())
            for (p, x), y in zip(jax.tree_util.tree_flatten_with_path(a)[0], jax.tree.leaves(b))}


def test_group_takes_the_updates_of_one_at_a_time(data, configs):
    cfgs = [replace(c, epochs=1) for c in configs]
    group = train_group(cfgs, data, verbose=False)
    for c, g in zip(cfgs, group):
        one = T.train_many(c, data, verbose=False)
        assert g.config == c and g.epoch == one.epoch == 1
        assert jax.tree.map(np.shape, g.variables) == jax.tree.map(np.shape, one.variables)
        # float rounding of the batched products only. The out layer's bias under the L1
        # loss: its gradient is a sum of +-1 / (B d) per sample, zero up to rounding in a
        # column whose samples fall evenly above and below their targets, and Adam scales
        # a 1e-10 gradient to a step of 0.1 lr; over epochs such steps feed back into
        # every layer (measured: 2 epochs, 1e-7 -> 6e-4 in one member), so one epoch here
        for name, d in _leaf_diffs(g.variables, one.variables).items():
            assert d < (c.lr if name == "['params']['out']['bias']" else 1e-6), \
                (c.action_space, name, d)
        np.testing.assert_allclose(g.curves["test_loss"], one.curves["test_loss"], rtol=1e-4)
        np.testing.assert_allclose(g.curves["init_test_loss"], one.curves["init_test_loss"],
                                   rtol=1e-6)


def test_members_of_other_seeds_take_that_seeds_updates(data, configs, tmp_path):
    """Seeds are a member field: a group of one network under three seeds is
    train_many's run of each seed (initial weights, minibatch order, noise)."""
    cfgs = [replace(configs[2], epochs=1, seed=s) for s in (0, 3, 7)]
    dirs = [tmp_path / f"s{c.seed}" for c in cfgs]
    group = train_group(cfgs, data, dirs, verbose=False)
    many = T.train_many(cfgs[0], data, (0, 3, 7), verbose=False)
    for i, (c, g) in enumerate(zip(cfgs, group)):
        assert g.seeds == (c.seed,) and T.read_run(dirs[i]).seeds == (c.seed,)
        one = jax.tree.map(lambda a, i=i: a[i:i + 1], many.variables)
        for name, d in _leaf_diffs(g.variables, one).items():
            assert d < (c.lr if name == "['params']['out']['bias']" else 1e-6), (c.seed, name, d)
        np.testing.assert_allclose(g.curves["test_loss"], np.asarray(many.curves["test_loss"])
                                   [:, i:i + 1], rtol=1e-4)
    # the seeds differ: different networks
    assert max(_leaf_diffs(group[0].variables, group[1].variables).values()) > 1e-3
    with pytest.raises(ValueError, match="same configuration and the same data"):
        train_group([cfgs[0], cfgs[0]], data, verbose=False)


def test_group_checkpoints_resume_and_load(data, configs, tmp_path):
    dirs = [tmp_path / s for s in SPACES]
    train_group(configs, data, dirs, stop_after=1, verbose=False)
    assert all(T.saved_epochs(d) == [1] for d in dirs)
    resumed = train_group(configs, data, dirs, verbose=False)
    whole = train_group(configs, data, verbose=False)
    for d, r, w in zip(dirs, resumed, whole):
        assert max(_leaf_diffs(r.variables, w.variables).values()) == 0.0  # the same program
        loaded = T.load(d)
        assert loaded.epoch == 2 and max(_leaf_diffs(loaded.variables, r.variables).values()) == 0
        assert loaded.curves["test_loss"] == r.curves["test_loss"]
        again = T.train_many(loaded.config, data, (loaded.config.seed,), d, verbose=False)
        assert again.epoch == 2  # train_many finds the member finished
    with pytest.raises(ValueError, match="different epochs"):
        train_group([replace(c, epochs=3) for c in configs], data,
                    [dirs[0], dirs[1], tmp_path / "fresh"], verbose=False)


def test_members_with_datasets_of_their_own_take_their_own_updates(data):
    """Two estimators and two policies, each on its own dataset (other sizes: other
    minibatch counts, test chunks) and with its own input noise and learning-rate
    schedule, grouped: each member as train_many alone."""
    other = synthetic(k=14, t=45, seed=4)  # fewer rollouts, shorter: fewer minibatches
    # the policies one epoch: after more, the L1 output bias's rounding (above) spreads
    # (the structured targets of `other` are noise to which an L1 fit is so sensitive that
    # float rounding alone moves it 1e-3 in an epoch, grouped or not: PD there, the
    # narrower output and the fewer minibatches on one member)
    for cfgs, sets, tol in (([replace(TINY, network="estimator", epochs=2, lr=1e-3),
                              replace(TINY, network="estimator", epochs=2, lr=1e-3,
                                      input_noise=0.2, lr_schedule="cosine")],
                             (data, other), 2e-5),
                            ([replace(TINY, epochs=1, lr=1e-3, input_noise=0.1),
                              replace(TINY, action_space="structured", epochs=1, lr=1e-3)],
                             (other, data), 1e-6)):
        group = train_group(cfgs, list(sets), verbose=False, names=["a", "b"])
        for c, d, g in zip(cfgs, sets, group):
            one = T.train_many(c, d, verbose=False)
            assert g.config == c and g.epoch == one.epoch == c.epochs
            assert jax.tree.map(np.shape, g.variables) == jax.tree.map(np.shape, one.variables)
            for name, diff in _leaf_diffs(g.variables, one.variables).items():
                bias = name == "['params']['out']['bias']"  # the L1 bias, as above
                assert diff < (c.lr if bias else tol), (c.network, name, diff)
            np.testing.assert_allclose(g.curves["test_loss"], one.curves["test_loss"],
                                       rtol=1e-3)
            np.testing.assert_allclose(g.curves["train_loss"], one.curves["train_loss"],
                                       rtol=1e-3)
        # the two members differ: the grouping did not give one member's data to both
        first = [np.asarray(g.variables["params"]["dense_0"]["kernel"]) for g in group]
        assert np.abs(first[0] - first[1]).max() > 1e-3


def test_group_resumes_from_the_latest_common_epoch(data, configs, tmp_path):
    """A group stopped while saving its members leaves one an epoch ahead: the group
    resumes all from the epoch every member holds and ends as one uninterrupted run."""
    dirs = [tmp_path / s for s in SPACES[:2]]
    cfgs = [replace(c, epochs=3) for c in configs[:2]]
    train_group(cfgs, data, dirs, stop_after=1, verbose=False)
    T.train_many(cfgs[0], data, (cfgs[0].seed,), dirs[0], stop_after=1, verbose=False)
    assert T.saved_epochs(dirs[0]) == [1, 2] and T.saved_epochs(dirs[1]) == [1]
    resumed = train_group(cfgs, data, dirs, verbose=False)
    whole = train_group(cfgs, data, verbose=False)
    for r, w in zip(resumed, whole):
        assert r.epoch == 3 and max(_leaf_diffs(r.variables, w.variables).values()) == 0.0
        assert len(r.curves["test_loss"]) == 3


def test_group_refuses_what_it_cannot_share(data, configs):
    with pytest.raises(ValueError, match="may differ only in"):
        train_group([configs[0], replace(configs[1], n_hist=5)], data)
    with pytest.raises(ValueError, match="may differ only in"):
        train_group([configs[0], replace(configs[1], epochs=7)], data)
    with pytest.raises(ValueError, match="would be the same network"):
        train_group([configs[0], configs[0]], data)
    with pytest.raises(ValueError, match="networks of one kind"):
        train_group([replace(configs[0], network="estimator"), configs[1]], data)
    with pytest.raises(ValueError, match="two or more"):
        train_group(configs[:1], data)
    with pytest.raises(ValueError, match="2 datasets / 3 groups for 3 configurations"):
        train_group(configs, [data, data])
    with pytest.raises(ValueError, match="share a run directory"):
        train_group(configs[:2], data, ["same", "same"])


def test_train_all_trains_every_kind_in_one_step_as_one_at_a_time(data, tmp_path):
    """learning.train_group.train_all: policies, an estimator and an end-to-end network of
    two datasets as one jitted step (the end-to-end network split into its estimator
    layers, stacked with the estimator, and its policy layers, stacked with the
    policies): each member as train_many alone, saved and loaded as its own run."""
    from learning.train_group import train_all

    other = synthetic(k=14, t=45, seed=4)  # other minibatch counts and test chunks
    cfgs = [replace(TINY, network="estimator", epochs=1, lr=1e-3, start_oversample=2,
                    start_window_ms=10),
            replace(TINY, epochs=1, lr=1e-3, input_noise=0.1),
            replace(TINY, network="end_to_end", epochs=1, lr=1e-3, lr_schedule="cosine"),
            replace(TINY, action_space="structured", epochs=1, lr=1e-3),
            replace(TINY, network="end_to_end", epochs=1, lr=1e-3)]
    sets = [data, other, data, data, other]
    dirs = [tmp_path / str(i) for i in range(len(cfgs))]
    got = train_all(cfgs, sets, dirs, verbose=False)
    for c, d, g, out in zip(cfgs, sets, got, dirs):
        one = T.train_many(c, d, verbose=False)
        assert g.config == c and g.epoch == one.epoch == 1
        assert jax.tree.map(np.shape, g.variables) == jax.tree.map(np.shape, one.variables)
        # zero gradients in exact arithmetic take Adam steps of up to lr from rounding:
        # the L1 output biases (above), and at every step the end-to-end network's latent
        # bias (its latent enters a bias-free layer before a batch norm, which removes any
        # shift: up to lr per minibatch); that bias's shift moves the next batch norm's
        # running mean by up to sum_j |W0[j, i]| times it
        pol = one.variables["params"].get("policy")
        steps = T.prepare(c, d)[0].x_train.shape[0] // c.batch_size
        latent = c.lr * steps
        w0 = np.abs(np.asarray(pol["dense_0"]["kernel"])).sum(-2).max() if pol else 0.0
        for name, diff in _leaf_diffs(g.variables, one.variables).items():
            tol = {"['params']['estimator']['out']['bias']": latent,
                   "['batch_stats']['policy']['bn_0']['mean']": latent * w0,
                   "['params']['out']['bias']": c.lr,
                   "['params']['policy']['out']['bias']": c.lr}.get(name, 1e-5)
            assert diff < tol, (c.network, name, diff)
        np.testing.assert_allclose(g.curves["test_loss"], one.curves["test_loss"], rtol=1e-4)
        np.testing.assert_allclose(g.curves["train_loss"], one.curves["train_loss"], rtol=1e-4)
        np.testing.assert_allclose(g.curves["init_test_loss"], one.curves["init_test_loss"],
                                   rtol=1e-6)
        loaded = T.load(out)
        assert loaded.epoch == 1 and max(_leaf_diffs(loaded.variables, g.variables).values()) == 0
    with pytest.raises(ValueError, match="must share n_hist"):
        train_all([cfgs[0], replace(cfgs[2], n_hist=5)], data)
    with pytest.raises(ValueError, match="must share epochs"):
        train_all([cfgs[1], replace(cfgs[0], epochs=2)], data)
    with pytest.raises(ValueError, match="one phase encoding"):
        train_all([replace(cfgs[1], phase_encoding="circle"), cfgs[2]], data)
    with pytest.raises(ValueError, match="would be the same network"):
        train_all([cfgs[1], cfgs[1]], data)
