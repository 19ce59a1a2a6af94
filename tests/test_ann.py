"""The 7-16-16 ANN and eqs (6)-(8)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadstep.model import ann

CFG = ann.ANNConfig()


def test_genome_layout_is_400_genes_and_round_trips():
    assert CFG.n_genes == 7 * 16 + 16 + 16 * 16 + 16 == 400
    g = jax.random.normal(jax.random.key(0), (CFG.n_genes,))
    p = ann.unflatten(CFG, g)
    assert p.w1.shape == (7, 16) and p.b1.shape == (16,)
    assert p.w2.shape == (16, 16) and p.b2.shape == (16,)
    np.testing.assert_array_equal(ann.flatten(p), g)


def test_wrong_genome_length_is_a_clear_error():
    with pytest.raises(ValueError, match="needs 400"):
        ann.unflatten(CFG, jnp.zeros(399))


def test_sigmoid_is_eq_6_with_t_0_2():
    s = jnp.array([-1.0, 0.0, 0.3])
    np.testing.assert_allclose(ann.sigmoid(CFG, s), 1 / (1 + np.exp(-np.asarray(s) / 0.2)), rtol=1e-6)


def test_outputs_and_cpg_parameters_stay_in_range():
    genomes = 3.0 * jax.random.normal(jax.random.key(1), (64, CFG.n_genes))
    inputs = jax.random.uniform(jax.random.key(2), (64, 7), minval=-3, maxval=3)
    out = jax.vmap(lambda g, x: ann.forward(CFG, ann.unflatten(CFG, g), x))(genomes, inputs)
    assert out.shape == (64, 16)
    assert float(out.min()) >= 0 and float(out.max()) <= 1
    feed, b = ann.cpg_params(out)
    assert feed.shape == b.shape == (64, 8)
    assert float(feed.min()) >= -1.5 and float(feed.max()) <= 1.5
    assert float(b.min()) >= 1.0 and float(b.max()) <= 8.0


def test_eqs_7_and_8_map_outputs_pairwise():
    o = jnp.array([0.0, 1.0] * 4 + [1.0, 0.0] * 4)
    feed, b = ann.cpg_params(o)
    np.testing.assert_allclose(feed, [-1.5] * 4 + [1.5] * 4)
    np.testing.assert_allclose(b, [8.0] * 4 + [1.0] * 4)


def test_prior_mean_gives_the_prior_feed_and_b_for_any_input():
    p = ann.unflatten(CFG, ann.prior_mean(CFG))
    for x in (jnp.zeros(7), jnp.ones(7), -jnp.ones(7)):
        feed, b = ann.cpg_params(ann.forward(CFG, p, x))
        np.testing.assert_allclose(feed, CFG.prior_feed, atol=1e-5)
        np.testing.assert_allclose(b, CFG.prior_b, atol=1e-5)


def test_prior_outside_eqs_range_is_rejected():
    with pytest.raises(ValueError, match="prior_b"):
        ann.prior_mean(ann.ANNConfig(prior_b=9.0))
