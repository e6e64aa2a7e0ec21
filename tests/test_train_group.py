"""learning.train_group: the policies of three action spaces trained as one vmapped
group take learning.train's updates, save run directories of their own and resume."""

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


def test_group_refuses_what_it_cannot_share(data, configs):
    with pytest.raises(ValueError, match="differ only in action_space"):
        train_group([configs[0], replace(configs[1], input_noise=0.5)], data)
    with pytest.raises(ValueError, match="one configuration per action space"):
        train_group([configs[0], configs[0]], data)
    with pytest.raises(ValueError, match="trains policies"):
        train_group([replace(configs[0], network="estimator"), configs[1]], data)
    with pytest.raises(ValueError, match="two or more"):
        train_group(configs[:1], data)
