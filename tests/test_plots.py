"""The analysis plots: what they compute (phases, gait bars, pitch) and that they draw real episodes."""

import numpy as np
import pytest

from quadstep import constants as C
from quadstep.model import rollout
from quadstep.viz import plots


def test_phase_lags_of_known_oscillations_are_recovered():
    t = np.arange(0, 6, 0.01)
    lags = np.array([0.0, 180.0, 270.0, 90.0])  # FL, FR, HL, HR behind FL (deg)
    sig = np.stack([np.sin(2 * np.pi * 1.3 * t - np.radians(a)) ** 3 for a in lags], axis=1)
    phase = plots.cpg_phase(sig)
    got = np.degrees(phase[:, [0]] - phase) % 360
    mid = slice(100, -100)  # away from the transform's edges
    np.testing.assert_allclose(np.median(got[mid], axis=0), lags, atol=3)


def test_crawl_lags_follow_the_crawl_order():
    # CRAWL_ORDER = HL, FL, HR, FR: each a quarter cycle after the one before
    assert plots.crawl_lags_deg() == {"FL": 0.0, "HR": 90.0, "FR": 180.0, "HL": 270.0}


def test_the_cpg_network_alone_runs_the_crawl_the_plot_marks():
    """The real oscillator network (eqs 1-3) with constant Feed and b: its swing CPGs' measured
    lags sit on the crawl lags that cpg.png draws dashed."""
    import jax
    import jax.numpy as jnp

    from quadstep.model import cpg

    cfg = cpg.CPGConfig()
    feed, b = jnp.full(8, -1.0), jnp.full(8, 4.5)

    def step(s, _):
        s = cpg.step(cfg, s, feed, b, 0.01)
        y = cpg.output(s)
        return s, y[:, 0] - y[:, 1]

    _, diff = jax.lax.scan(step, cpg.init(jax.random.key(0)), None, length=800)
    phase = plots.cpg_phase(np.asarray(diff)[300:, :4])
    got = np.degrees(phase[:, [C.FL]] - phase) % 360
    want = plots.crawl_lags_deg()
    for f, leg in enumerate(C.LEGS):
        err = (np.median(got[50:-50, f]) - want[leg] + 180) % 360 - 180
        assert abs(err) < 20, f"{leg}: lag {np.median(got[:, f]):.0f} deg, crawl {want[leg]:.0f}"


def test_contact_runs_are_the_gait_bars():
    mask = np.array([0, 1, 1, 0, 0, 1, 0, 1, 1, 1], bool)
    assert plots.contact_runs(mask, 0.5) == [(0.5, 1.0), (2.5, 0.5), (3.5, 1.5)]
    assert plots.contact_runs(np.zeros(4, bool), 0.1) == []


def test_pitch_is_nose_up_positive():
    a = np.radians(10)
    assert plots.pitch_deg(np.array([np.cos(a), 0, np.sin(a)])) == pytest.approx(10)
    assert plots.pitch_deg(np.array([[np.cos(a), 0, -np.sin(a)]]))[0] == pytest.approx(-10)


@pytest.fixture(scope="module")
def prior_episode(tiny_mjx, tiny_cfg):
    """The prior genome (a crawl from generation 0) from held-out start 0, on MJX."""
    from quadstep.model import ann

    ev = tiny_mjx.evaluate(
        ann.prior_mean(tiny_cfg.ann), rollout.run_starts(tiny_mjx.world, tiny_mjx.cfg, 0, "heldout")
    )
    return ev.summary, ev.trajectory


def test_episode_plots_draw_a_real_episode(prior_episode, tiny_world, tmp_path):
    import matplotlib.image as mpimg

    s, t = prior_episode
    dt, w = tiny_world.cfg.timestep, tiny_world
    paths = [
        plots.cpg_phases(t.cpg_y[0], t.active[0], tmp_path / "cpg.png", dt),
        plots.gait_diagram(
            t.contact_floor[0],
            t.contact_step[0],
            t.active[0],
            tmp_path / "gait.png",
            dt,
            int(s.steps_to_cross[0]),
        ),
        plots.torso_motion(
            t.pos[0], t.heading[0], t.active[0], tmp_path / "torso.png", dt, w.cfg.step_x, w.step_height
        ),
    ]
    for p in paths:
        img = mpimg.imread(p)
        assert img.shape[0] > 200 and img.shape[1] > 600, p
        assert img[..., :3].std() > 0.05, f"{p} is blank"
    # the feet do touch the floor in a real episode: the gait diagram has bars to draw
    assert any(plots.contact_runs(t.contact_floor[0][:, f], dt) for f in range(4))


def _rows(quartiles: bool):
    rows = []
    for g in range(6):
        r = {"generation": g, "best": 10.0 + g, "mean": 5.0 + g, "std": 1.0}
        if quartiles:
            r.update(worst=1.0 + g, q25=4.0 + g, median=5.0 + g, q75=6.0 + g)
        rows.append(r)
    return rows


def test_fitness_spread_draws_quartiles_when_recorded(tmp_path):
    import matplotlib.image as mpimg

    a = mpimg.imread(plots.fitness_spread(_rows(True), tmp_path / "q.png", "min"))
    b = mpimg.imread(plots.fitness_spread(_rows(False), tmp_path / "s.png", "min"))  # older metrics.csv
    assert a.shape == b.shape and np.abs(a - b).sum() > 0
    # metrics.csv rows read back as strings work too
    strings = [{k: str(v) for k, v in r.items()} for r in _rows(True)]
    assert plots.fitness_spread(strings, tmp_path / "str.png", "mean").stat().st_size > 5000


def test_fitness_labels_name_the_configured_aggregate(tmp_path):
    """fitness.png's axis says what a genome's fitness is: the worst start by default."""
    from quadstep import config

    assert config.default_config().rollout.aggregate == "min"
    assert plots.aggregate_label("min") == "worst of its starts"
    assert plots.aggregate_label("mean") == "mean over its starts"
    assert plots.aggregate_label("q25") == "25th percentile of its starts"
    rows = [{**r, "best_ever": r["best"]} for r in _rows(True)]
    assert plots.fitness_curve(rows, tmp_path / "f.png", "q25").stat().st_size > 5000
