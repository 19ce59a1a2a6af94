"""Choosing the stop at success's rule from traced runs (``experiments/stop_rule.py``).

A rule for ``ga.until_success`` (a validation and a confirmation threshold, each asked
of both engines) is judged by what it would have done: when it stops, and whether the
genome that stopped it then passes the held-out judgement.  Running every rule as its
own set of runs would cost a study per rule; but the check only reads the state, so one
traced run per seed, which evolves exactly as ``python -m quadstep.train`` does and
records, after every block, each champion candidate's success from each start set in
each engine, answers every rule at once:

- ``trace(cfg, seed)``: the run's blocks, with the seconds each took, and per new
  candidate its success from the validation starts natively (all candidates), and, for
  one that reaches ``floor`` there, from the validation, confirmation and held-out starts
  in both engines, with the seconds each stage took.
- ``replay(trace, rule)``: where the rule stops (the first block with a candidate that
  passes it), its estimated time (the run's measured start-up and blocks, plus the stages
  the rule itself would have run: the held-out ones are the trace's, not the rule's) and
  that candidate's held-out success; a rule that never stops falls back to the run's end.

The held-out starts are looked at here only to score rules; a rule chosen by looking at
these seeds is then judged on seeds it never saw (``docs/strategies.md``, "The stop rule:
28 of 32, twice").
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import numpy as np

from quadstep import engines
from quadstep.evolve import generation as evolve
from quadstep.model import rollout
from quadstep.model import world as world_mod
from quadstep.runs import champion

if TYPE_CHECKING:
    from quadstep.config import Config

SETS = ("validation", "confirmation", "heldout")
ENGINES = ("native", "mjx")


def trace(cfg: Config, seed: int, floor: float = 0.8, log: Any = print) -> dict[str, Any]:
    """One run of ``ga.generations`` traced (see the module docstring).

    Args:
      cfg: the run's config (its ``until_success`` is ignored: the trace runs every block).
      seed: the run's seed.
      floor: a candidate reaching this native validation success (0-1) is run from every
        set in both engines.

    Returns a JSON-able dict: seed, setup_s (seconds to the first block: imports of the
    process aside, building and compiling), blocks (one per block: generation,
    block_s, native_validation_s, candidates: [{key, generation_found, rates: {set: {engine:
    rate}}, stage_s: {set: {engine: s}}}]), final (the champion ``champion.choose_champion``
    picks after the last block, with this config's rule: chosen_from, heldout {engine: rate}).
    """
    t0 = time.perf_counter()
    world = world_mod.load(cfg.world)
    engine = engines.resolve(cfg.rollout.engine)
    batch, replicated = evolve.shardings(engine)
    ev = evolve.Evolver(world, cfg, seed, sharding=batch, replicated=replicated, engine=engine)
    state, mx, total = ev.init(), ev.model(), np.int32(cfg.ga.generations)
    block = ev.block.lower(mx, state, total).compile()
    n = 1 + cfg.ga.champion_candidates
    starts = {s: rollout.run_starts(world, cfg, seed, s) for s in SETS}
    val_batch = engines.make(world, cfg, n, cfg.ga.champion_starts, name="native")
    singles = {s: engines.make(world, cfg, 1, int(starts[s].qpos.shape[0]), name="native") for s in SETS}
    an = engines.make(world, cfg, name="mjx", record=True)
    out: dict[str, Any] = {"seed": seed, "setup_s": time.perf_counter() - t0, "blocks": []}
    seen: set[bytes] = set()
    history: list[tuple[int, np.ndarray, float]] = []
    while int(state.generation) < cfg.ga.generations:
        t = time.perf_counter()
        state, _ = block(mx, state, total)
        jax.block_until_ready(state)
        row: dict[str, Any] = {"generation": int(state.generation) - 1, "block_s": time.perf_counter() - t}
        if not history or history[-1][0] != int(state.best_generation):  # a new record (one per block)
            history.append(
                (int(state.best_generation), np.asarray(state.best_genome), float(state.best_fitness))
            )
        genomes, _, gens = evolve.champion_candidates(state, cfg.ga.champion_candidates)
        genomes = np.asarray(genomes, np.float32)
        new = [i for i, g in enumerate(genomes) if g.tobytes() not in seen]
        seen.update(genomes[i].tobytes() for i in new)
        row["candidates"], row["native_validation_s"] = [], 0.0
        if new:
            t = time.perf_counter()
            pick = [genomes[i] for i in new]
            rates = val_batch.run(np.stack(pick), starts["validation"]).success.mean(axis=1)
            row["native_validation_s"] = time.perf_counter() - t
            for i, r in zip(new, rates, strict=False):
                c = {"key": genomes[i].tobytes().hex()[:16], "generation_found": int(gens[i])}
                c["rates"] = {"validation": {"native": float(r)}}
                c["stage_s"] = {}
                if r >= floor:
                    _all_stages(c, genomes[i], starts, singles, an)
                row["candidates"].append(c)
        out["blocks"].append(row)
        log(
            f"seed {seed}: generation {row['generation']}, {len(new)} new candidates, best native validation "
            f"{max([c['rates']['validation']['native'] for c in row['candidates']], default=float('nan')):.2f}"
        )
    # a rule that never stops ends as the run does: the final choice, then the judgement
    choice = champion.choose_champion(an, cfg, seed, state, history)
    g = np.asarray(choice["best"].genome, np.float32)
    out["final"] = {
        "chosen_from": choice["chosen_from"],
        "heldout": {
            "native": float(singles["heldout"].evaluate(g, starts["heldout"]).success.mean()),
            "mjx": float(an.evaluate(g, starts["heldout"]).success.mean()),
        },
    }
    return out


def _all_stages(c: dict, genome: np.ndarray, starts: dict, singles: dict, an: Any) -> None:
    for s in SETS:
        c["rates"].setdefault(s, {})
        c["stage_s"][s] = {}
        if s != "validation":
            t = time.perf_counter()
            c["rates"][s]["native"] = float(singles[s].evaluate(genome, starts[s]).success.mean())
            c["stage_s"][s]["native"] = time.perf_counter() - t
        t = time.perf_counter()
        c["rates"][s]["mjx"] = float(an.evaluate(genome, starts[s]).success.mean())
        c["stage_s"][s]["mjx"] = time.perf_counter() - t


class Rule(NamedTuple):
    """Stop once a candidate reaches ``validation`` (0-1) from the validation starts and
    ``confirmation`` from the confirmation starts (None: no confirmation), in both engines."""

    validation: float
    confirmation: float | None = None

    def passes(self, rates: dict) -> bool | None:
        """Whether a traced candidate passes (None: the trace lacks the rates to say)."""
        if rates["validation"]["native"] < self.validation:
            return False
        if "mjx" not in rates["validation"]:
            return None  # below the trace's floor yet above this rule's bar
        ok = rates["validation"]["mjx"] >= self.validation
        if self.confirmation is not None:
            ok = ok and min(rates["confirmation"].values()) >= self.confirmation
        return ok


def replay(tr: dict[str, Any], rule: Rule, judge_rate: float = 0.8) -> dict[str, Any]:
    """What ``rule`` would have done on the traced run ``tr`` (see the module docstring).

    Returns: stopped (bool), generation, time_s (estimated wall time to the stop, or to the
    last block), heldout {mjx, native} of the stopping candidate (None where the rule ran to
    the end: the run's final choice is not traced), succeeded (both engines reach
    ``judge_rate``; None when unknown), undecided (a candidate the trace cannot judge).
    """
    t = tr["setup_s"]
    undecided = False
    for b in tr["blocks"]:
        t += b["block_s"] + b["native_validation_s"]
        for c in b["candidates"]:
            verdict = rule.passes(c["rates"])
            undecided |= verdict is None
            t += sum(c["stage_s"][s][e] for s, e in _stages_run(rule, c["rates"]))
            if verdict:
                h = c["rates"]["heldout"]
                ok = min(h.values()) >= judge_rate
                return {"stopped": True, "generation": b["generation"], "time_s": t, "heldout": h,
                        "succeeded": ok, "undecided": undecided}  # fmt: skip
    h = tr["final"]["heldout"]
    return {"stopped": False, "generation": tr["blocks"][-1]["generation"], "time_s": t, "heldout": h,
            "succeeded": min(h.values()) >= judge_rate, "undecided": undecided}  # fmt: skip


def _stages_run(rule: Rule, rates: dict) -> list[tuple[str, str]]:
    """The (set, engine) stages after native validation that the rule's check would run
    on a candidate with these traced rates (each only if the one before it passed)."""
    if "mjx" not in rates["validation"] or rates["validation"]["native"] < rule.validation:
        return []
    stages = [("validation", "mjx")]
    if rule.confirmation is None or rates["validation"]["mjx"] < rule.validation:
        return stages
    stages.append(("confirmation", "native"))
    if rates["confirmation"]["native"] >= rule.confirmation:
        stages.append(("confirmation", "mjx"))
    return stages


GRID = tuple(
    Rule(v / 32, None if c is None else c / 32) for v in (26, 27, 28, 29) for c in (None, 26, 27, 28, 29, 30)
)
"""The rules the report compares: 26-29 of 32 validation starts; no confirmation, or 26-30
of 32 confirmation starts."""


def table(traces: list[dict[str, Any]], rules: tuple[Rule, ...] = GRID) -> str:
    """A markdown table: per rule, over the traced seeds, successes (held-out, both
    engines), false stops, seeds run to the budget, and the median and worst estimated
    time to success (a failed seed counts as never)."""
    lines = [
        "| validation | confirmation | succeeded | false stops | ran to the budget | median time (s) | worst (s) |",
        "|---|---|---|---|---|---|---|",
    ]
    for rule in rules:
        res = [replay(tr, rule) for tr in traces]
        times = sorted(r["time_s"] if r["succeeded"] else np.inf for r in res)
        med, worst = float(np.median(times)), times[-1]
        show = lambda x: "never" if not np.isfinite(x) else f"{x:.0f}"  # noqa: E731
        conf = "none" if rule.confirmation is None else f"{rule.confirmation * 32:.0f}/32"
        lines.append(
            f"| {rule.validation * 32:.0f}/32 | {conf} | {sum(bool(r['succeeded']) for r in res)}/{len(res)} "
            f"| {sum(r['stopped'] and not r['succeeded'] for r in res)} | {sum(not r['stopped'] for r in res)} "
            f"| {show(med)} | {show(worst)} |" + (" (undecided)" if any(r["undecided"] for r in res) else "")
        )
    return "\n".join(lines)


def per_seed(traces: list[dict[str, Any]], rule: Rule) -> str:
    """A markdown table of one rule's replay, seed by seed."""
    lines = [
        "| seed | stopped after generation | time (s) | held-out MJX | native |",
        "|---|---|---|---|---|",
    ]
    for tr in traces:
        r = replay(tr, rule)
        h = r["heldout"]
        at = r["generation"] if r["stopped"] else f"no ({r['generation'] + 1} generations)"
        lines.append(
            f"| {tr['seed']} | {at} | {r['time_s']:.0f} | {round(h['mjx'] * 32)}/32 | {round(h['native'] * 32)}/32 |"
        )
    return "\n".join(lines)
