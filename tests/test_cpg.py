"""The Matsuoka CPG network: oscillation, Feed -> amplitude, b -> period, crawl order."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadstep import constants as C
from quadstep.model import cpg

DT = 0.01
CFG = cpg.CPGConfig()


@jax.jit
def _simulate(feed, b, key):
    """40 s of the network at constant Feed (8,) and b (8,): y1 - y2 (T, 8)."""

    def body(s, _):
        s = cpg.step(CFG, s, feed, b, DT)
        y = cpg.output(s)
        return s, y[:, 0] - y[:, 1]

    _, d = jax.lax.scan(body, cpg.init(key), None, length=4000)
    return d


def simulate(feed, b, seed=0):
    feed = jnp.full(8, feed, jnp.float32) if np.ndim(feed) == 0 else jnp.asarray(feed, jnp.float32)
    b = jnp.full(8, b, jnp.float32) if np.ndim(b) == 0 else jnp.asarray(b, jnp.float32)
    return np.asarray(_simulate(feed, b, jax.random.key(seed)))[2000:]  # settled half


def crossings(s):
    i = np.nonzero((s[:-1] < 0) & (s[1:] >= 0))[0]
    return (i + (-s[i]) / (s[i + 1] - s[i])) * DT


def period(s):
    return float(np.median(np.diff(crossings(s))))


def lag_deg(ref, other):
    """Mean phase lag of `other` behind `ref` (deg, in [0, 360))."""
    cr, co = crossings(ref), crossings(other)
    per = np.median(np.diff(cr))
    lags = []
    for t in cr[1:-1]:
        j = np.argmin(np.abs(co - t))
        lags.append((co[j] - t) / per * 2 * np.pi)
    return float(np.degrees(np.angle(np.mean(np.exp(1j * np.array(lags))))) % 360)


def test_oscillation_condition_holds_for_every_b_the_ann_can_make():
    lo = 1 + CFG.tau / CFG.tau_prime
    assert lo < CFG.a < 1 + 1.0  # b_min = 1 from eq (8)
    CFG.check(b_min=1.0)
    with pytest.raises(ValueError, match="oscillation condition"):
        cpg.CPGConfig(a=2.5).check(b_min=1.0)
    with pytest.raises(ValueError, match="oscillation condition"):
        cpg.CPGConfig(a=1.2).check()


@pytest.mark.parametrize("b", [1.0, 4.5, 8.0])
@pytest.mark.parametrize("feed", [-1.5, 0.0, 1.5])
def test_sustained_oscillation_at_range_corners(feed, b):
    d = simulate(feed, b)
    for i in range(8):
        amp = d[:, i].max() - d[:, i].min()
        assert amp > 0.1, f"CPG {i} does not oscillate at Feed {feed}, b {b}"
        assert len(crossings(d[:, i])) >= 20


def test_feed_raises_the_amplitude_monotonically():
    feeds = np.linspace(-1.5, 1.5, 7)
    amps = [np.ptp(simulate(f, 4.5)[:, 0]) / 2 for f in feeds]
    assert np.all(np.diff(amps) > 0), amps
    assert amps[-1] > 3 * amps[0]


def test_b_shortens_the_period_monotonically():
    bs = np.linspace(1.0, 8.0, 8)
    periods = [period(simulate(0.0, b)[:, 0]) for b in bs]
    assert np.all(np.diff(periods) < 0), periods
    assert periods[0] > 1.8 * periods[-1]


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("feed,b", [(-1.0, 4.5), (1.5, 1.0), (0.0, 8.0), (-1.5, 2.5)])
def test_swing_cpgs_settle_to_the_crawl_order(feed, b, seed):
    """Each leg a quarter cycle after the previous in CRAWL_ORDER (HL, FL, HR, FR)."""
    d = simulate(feed, b, seed)
    order = C.CRAWL_ORDER
    for prev, nxt in zip(order, order[1:] + order[:1], strict=False):
        lag = lag_deg(d[:, prev], d[:, nxt])
        assert abs(lag - 90) <= 15, f"{C.LEGS[nxt]} lags {C.LEGS[prev]} by {lag:.0f} deg"


@pytest.mark.parametrize("feed,b", [(-1.0, 4.5), (1.0, 2.0), (0.0, 8.0)])
def test_lift_leads_its_own_swing_by_a_quarter_cycle(feed, b):
    """Lift (joints 2-3) highest in mid forward swing: it leads the swing by about 90 deg."""
    d = simulate(feed, b)
    for leg in range(4):
        lag = lag_deg(d[:, leg], d[:, 4 + leg])
        assert abs(lag - 270) <= 25, f"{C.LEGS[leg]} lift lags its swing by {lag:.0f} deg"


def test_targets_follow_eqs_4_and_5():
    x = jnp.array(np.random.default_rng(0).normal(size=(8, 2)), jnp.float32)
    st = cpg.CPGState(x=x, v=jnp.zeros((8, 2)))
    t = np.asarray(cpg.targets(CFG, st)).reshape(4, 3)
    y = np.maximum(np.asarray(x), 0)
    np.testing.assert_allclose(t[:, 0], np.radians(50) * (y[:4, 0] - y[:4, 1]), rtol=1e-6)
    np.testing.assert_allclose(t[:, 1], np.radians(60) * (y[4:, 0] - y[4:, 1]), rtol=1e-6)
    np.testing.assert_allclose(t[:, 2], t[:, 1])


def test_coupling_matrix_structure():
    w = cpg.coupling_matrix(CFG)
    assert w.shape == (8, 8)
    assert np.all(w[:4, 4:] == 0), "lift CPGs must not feed back into the swing ring"
    assert np.all(np.diag(w) == 0)
