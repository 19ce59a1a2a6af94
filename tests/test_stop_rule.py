"""The stop rules' replay (quadstep.studies.stop_rule): on a trace written by hand, each rule
stops where its check would have, pays for the stages it would have run, and falls back to
the run's end when nothing passes.  (The trace itself is a real run: experiments/stop_rule.py.)"""

import math

from quadstep.studies import stop_rule
from quadstep.studies.stop_rule import Rule


def _cand(val_n, val_m=None, conf_n=None, conf_m=None, held=(0.5, 0.5)):
    rates = {"validation": {"native": val_n}}
    stage_s = {}
    if val_m is not None:  # traced in full
        rates["validation"]["mjx"] = val_m
        rates["confirmation"] = {"native": conf_n, "mjx": conf_m}
        rates["heldout"] = {"native": held[0], "mjx": held[1]}
        stage_s = {s: {"native": 1.0, "mjx": 10.0} for s in stop_rule.SETS}
    return {"key": "k", "generation_found": 0, "rates": rates, "stage_s": stage_s}


TRACE = {
    "seed": 0,
    "setup_s": 20.0,
    "blocks": [
        {"generation": 4, "block_s": 25.0, "native_validation_s": 2.0, "candidates": [_cand(0.5)]},
        {
            "generation": 9,
            "block_s": 25.0,
            "native_validation_s": 2.0,
            "candidates": [_cand(27 / 32, 27 / 32, 25 / 32, 25 / 32, held=(0.9, 0.7))],
        },
        {
            "generation": 14,
            "block_s": 25.0,
            "native_validation_s": 2.0,
            "candidates": [_cand(29 / 32, 29 / 32, 30 / 32, 29 / 32, held=(0.95, 0.9))],
        },
    ],
    "final": {"chosen_from": "best so far", "heldout": {"native": 0.95, "mjx": 0.9}},
}


def test_a_rule_without_confirmation_stops_at_the_first_pass():
    r = stop_rule.replay(TRACE, Rule(26 / 32))
    assert r["stopped"] and r["generation"] == 9 and r["succeeded"] is False  # a false stop
    assert math.isclose(r["time_s"], 20 + 2 * 27 + 10)  # two blocks, one MJX validation


def test_the_confirmation_refuses_the_lucky_candidate():
    r = stop_rule.replay(TRACE, Rule(26 / 32, 26 / 32))
    assert r["stopped"] and r["generation"] == 14 and r["succeeded"] is True
    # block 2: MJX validation and native confirmation (failed); block 3: all three stages
    assert math.isclose(r["time_s"], 20 + 3 * 27 + (10 + 1) + (10 + 1 + 10))


def test_a_rule_that_never_stops_ends_as_the_run():
    r = stop_rule.replay(TRACE, Rule(30 / 32))
    assert not r["stopped"] and r["succeeded"] is True and r["heldout"] == TRACE["final"]["heldout"]
    assert math.isclose(r["time_s"], 20 + 3 * 27)


def test_a_candidate_below_the_traces_floor_is_undecided_only_above_the_rules_bar():
    assert Rule(26 / 32).passes(_cand(0.5)["rates"]) is False
    assert Rule(26 / 32).passes(_cand(27 / 32)["rates"]) is None


def test_the_table_has_a_row_per_rule():
    text = stop_rule.table([TRACE])
    assert text.count("\n") == 1 + len(stop_rule.GRID)
    assert "| 26/32 | none | 0/1 | 1 | 0 |" in text
