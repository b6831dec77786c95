"""Breeder genetic algorithm (MODEL.md section 8).

Mühlenbein & Schlierkamp-Voosen, "Predictive models for the breeder genetic
algorithm I. Continuous parameter optimization", Evolutionary Computation
1(1), 1993.  One generation:

1. truncation selection: the best ``T`` fraction (default 0.15) of the
   ``lambda`` individuals (default 50) are the parents;
2. elitism: the best ``elites`` (default 1) pass unchanged, with their fitness;
3. each child has two distinct parents drawn uniformly from the selected and
   is their extended intermediate recombination
   ``x_child = x_p1 + c (x_p2 - x_p1)``, ``c ~ U[-d, 1 + d]`` per gene,
   ``d = 0.25``, clipped to the bounds;
4. breeder mutation: each gene with probability ``1/N`` (default) moves by
   ``+-rho (upper - lower) * sum_{i=0}^{k-1} a_i 2^-i``, sign +/- with
   probability 1/2, ``a_i = 1`` with probability ``1/k``; ``rho = 0.1``,
   ``k = 16`` (small steps are frequent, steps near the full range rare),
   clipped to the bounds.

Genes are continuous in ``[lower, upper]``; the design that is evaluated is
discrete: each gene rounded to the nearer of ``problem.discrete_values``
(default the bounds).  **Every offspring is a new design**: a child whose
design was evaluated before in the run, or already bred in this generation,
is bred again (new parents, recombination and mutation) up to
``max_tries`` times; if it is still a duplicate, genes chosen at random are
moved across the rounding midpoint one at a time until the design is new.
Only when that fails too (a small problem whose designs are nearly all
evaluated) is the duplicate kept; it costs no analysis and is counted
(``info["duplicates"]``).  Without this the population collapses onto a few
designs: truncation selection with 1/N mutation and rounding re-creates the
parents' designs, and the run evaluates a few hundred distinct designs in
200 generations.  Fitness (minimised) is
``f(design) + penalty * sum_j violation_j(design)`` (static penalty, default
weight 1e3: choose it so that one unit of violation outweighs any objective
gain).  A design whose evaluation fails gets fitness ``+inf`` and the run goes
on.  Each discrete design is evaluated once per run (an archive of every
evaluated design, saved with the state); a generation's new designs are
evaluated in one ``problem.f_many`` call, so ``n_forward`` counts distinct
designs.  Ties in fitness are broken at random (seeded), otherwise the same
few genotypes behind one design are always the ones selected.  Iteration 0 is the initial population (``x0`` plus uniform
random genes); ``max_iter`` counts the bred generations after it.

The state saved after every generation holds the genes, their objective,
violation and fitness, the archive and the numpy bit-generator state, so a resumed run
continues exactly as the uninterrupted one would have.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from topopt_gran.errors import InputError
from topopt_gran.checks import Param
from topopt_gran.optim import state as st
from topopt_gran.optim.base import Optimizer, Outcome, RunContext
from topopt_gran.optim.binary import Archive, discrete_values, discretise, is_high
from topopt_gran.optim.options import Option


# ---------------------------------------------------------------- operators
def initial_genes(rng: np.random.Generator, x0: np.ndarray, lower: np.ndarray,
                  upper: np.ndarray, size: int, include_x0: bool) -> np.ndarray:
    """``size`` individuals uniform in the bounds; the first is ``x0`` if asked."""
    genes = lower + rng.random((size, lower.size)) * (upper - lower)
    if include_x0:
        genes[0] = x0
    return genes


def truncation_count(population: int, fraction: float) -> int:
    """Number of selected parents: ``ceil(T * lambda)``, at least 2."""
    return max(2, int(np.ceil(fraction * population)))


def draw_parent_pairs(rng: np.random.Generator, n_selected: int, n_children: int):
    """Two distinct parents per child, uniform among the selected."""
    first = rng.integers(n_selected, size=n_children)
    second = rng.integers(n_selected - 1, size=n_children)
    second += second >= first  # skip the first parent: uniform over the others
    return first, second


def recombine(rng: np.random.Generator, p1: np.ndarray, p2: np.ndarray, d: float,
              lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Extended intermediate recombination, one ``c ~ U[-d, 1+d]`` per gene."""
    c = rng.uniform(-d, 1.0 + d, size=p1.shape)
    return np.clip(p1 + c * (p2 - p1), lower, upper)


def mutate(rng: np.random.Generator, genes: np.ndarray, probability: float, rho: float,
           precision: int, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Breeder mutation (Mühlenbein & Schlierkamp-Voosen 1993), clipped to the bounds."""
    hit = rng.random(genes.shape) < probability
    sign = np.where(rng.random(genes.shape) < 0.5, -1.0, 1.0)
    bits = rng.random(genes.shape + (precision,)) < 1.0 / precision
    delta = bits @ (2.0 ** -np.arange(precision))
    step = hit * sign * rho * (upper - lower) * delta
    return np.clip(genes + step, lower, upper)


def push_across(rng: np.random.Generator, genes: np.ndarray, values, accept) -> np.ndarray:
    """Move genes, in random order, across the rounding midpoint (each to a uniform value
    on the other side) until ``accept(genes)``; returns the last genes tried."""
    low, high = values
    genes = genes.copy()
    for i in rng.permutation(genes.size):
        mid = 0.5 * (low[i] + high[i])
        genes[i] = rng.uniform(low[i], mid) if genes[i] > mid else rng.uniform(np.nextafter(mid, high[i]), high[i])
        if accept(genes):
            break
    return genes


# ---------------------------------------------------------------- population
@dataclass
class Population:
    """Genes and evaluation of every individual (rows)."""

    genes: np.ndarray
    objective: np.ndarray
    violation: np.ndarray  # largest violation per individual
    fitness: np.ndarray

    def take(self, idx: np.ndarray) -> "Population":
        return Population(self.genes[idx], self.objective[idx], self.violation[idx],
                          self.fitness[idx])

    @staticmethod
    def concat(a: "Population", b: "Population") -> "Population":
        return Population(*(np.concatenate([getattr(a, k), getattr(b, k)])
                            for k in ("genes", "objective", "violation", "fitness")))

    def best(self) -> int:
        return int(np.argmin(self.fitness))  # first of equals: deterministic

    def to_state(self) -> dict:
        return {"genes": self.genes, "objective": self.objective,
                "violation": self.violation, "fitness": self.fitness}

    @staticmethod
    def from_state(saved: dict, n: int) -> "Population":
        genes = st.as_float_array(saved["genes"]).reshape(-1, n)
        return Population(genes, *(st.as_float_array(saved[k])
                                   for k in ("objective", "violation", "fitness")))


def _rng_from_state(state: dict) -> np.random.Generator:
    bit_gen = getattr(np.random, state["bit_generator"])()
    bit_gen.state = state
    return np.random.Generator(bit_gen)


# ---------------------------------------------------------------- optimiser
class BreederGA(Optimizer):
    """Breeder genetic algorithm on discrete (two-valued) designs."""

    name = "bga"
    needs_gradient = False
    default_max_iter = 200
    uses_seed = True
    evaluates_batches = True
    #: the archive ``{key: (objective, violation sum, max)}`` of the last run (or saved answer)
    last_archive: dict = {}

    @dataclass(frozen=True)
    class Options:
        """Breeder GA settings (defaults: MODEL.md section 8 / the thesis).

        population: lambda. truncation: T. elites: individuals kept unchanged.
        d: recombination extension. mutation_probability: per gene, None = 1/N.
        mutation_range: rho, fraction of (upper - lower). mutation_precision: k.
        penalty: weight of the summed constraint violation in the fitness.
        include_x0: seed the initial population with x0.
        max_tries: breedings tried per child before genes are pushed across the midpoint to
        make its design new.
        """

        population: int = 50
        truncation: float = 0.15
        elites: int = 1
        d: float = 0.25
        mutation_probability: float | None = None
        mutation_range: float = 0.1
        mutation_precision: int = 16
        penalty: float = 1e3
        include_x0: bool = True
        max_tries: int = 50

    option_specs = {  # types and ranges, checked when the optimiser is made (topopt_gran.optim.options)
        "population": Option(int, Param("individuals per generation (lambda)", "", 2, 100_000)),
        "truncation": Option(float, Param("fraction selected as parents (T)", "", 0.0, 1.0, low_open=True)),
        "elites": Option(int, Param("best individuals kept unchanged (< population)", "", 0, 100_000)),
        "d": Option(float, Param("extension of the intermediate recombination", "", 0.0, 10.0)),
        "mutation_probability": Option(float, Param("per-gene mutation probability; None = 1/N", "", 0.0, 1.0,
                                                    low_open=True), optional=True),
        "mutation_range": Option(float, Param("mutation step rho, fraction of (upper - lower)", "", 0.0, 1.0,
                                              low_open=True)),
        "mutation_precision": Option(int, Param("mutation precision k (smallest step rho 2^-(k-1))", "", 1, 64)),
        "penalty": Option(float, Param("weight of the summed constraint violation in the fitness", "", 0.0,
                                       1e12)),
        "include_x0": Option(bool, Param("seed the initial population with x0")),
        "max_tries": Option(int, Param("breedings per child before genes are pushed across the midpoint", "",
                                       1, 100_000)),
    }

    def __init__(self, **options: Any):
        super().__init__(**options)
        o = self.options
        if o.population < 2 or not 0 < o.truncation <= 1 or not 0 <= o.elites < o.population:
            raise InputError(f"bga options population={o.population}, truncation={o.truncation}, "
                             f"elites={o.elites}: need population >= 2, 0 < truncation <= 1 "
                             "and 0 <= elites < population")

    def check_problem(self, problem: Any) -> None:
        bounds = np.concatenate([np.ravel(problem.lower), np.ravel(problem.upper)])
        if not np.isfinite(bounds).all():
            raise InputError("the genetic algorithm samples inside the bounds, but the problem "
                             "has an infinite bound; give finite lower/upper bounds")

    # -- evaluation ------------------------------------------------------------
    def _evaluate(self, ctx: RunContext, genes: np.ndarray, values, archive: Archive
                  ) -> Population:
        """Evaluate the discrete designs of ``genes``: new designs in one f_many call."""
        objective, total, worst = archive.evaluate(ctx, is_high(genes, *values), values).T
        fitness = np.where(np.isfinite(objective), objective + self.options.penalty * total, np.inf)
        return Population(genes, objective, worst, fitness)

    # -- generations -------------------------------------------------------------
    def _breed(self, ctx: RunContext, pop: Population, rng: np.random.Generator,
               values, archive: Archive, tally: dict) -> Population:
        """One generation: truncation, elitism, then distinct new children, evaluated."""
        o = self.options
        # Ties (common: many genotypes round to one design) are broken at random,
        # otherwise the same few genotypes are always selected and diversity dies.
        order = np.lexsort((rng.random(pop.fitness.size), pop.fitness))
        selected = pop.genes[order[:truncation_count(o.population, o.truncation)]]
        taken: set[str] = set()
        children = np.array([self._new_child(ctx, rng, selected, values, archive, taken, tally)
                             for _ in range(o.population - o.elites)])
        children = self._evaluate(ctx, children, values, archive)
        return Population.concat(pop.take(order[:o.elites]), children)

    def _child(self, ctx: RunContext, rng: np.random.Generator, selected: np.ndarray) -> np.ndarray:
        """One recombined and mutated child of two distinct selected parents."""
        o = self.options
        first, second = draw_parent_pairs(rng, len(selected), 1)
        child = recombine(rng, selected[first[0]], selected[second[0]], o.d, ctx.lower, ctx.upper)
        probability = o.mutation_probability or 1.0 / ctx.lower.size
        return mutate(rng, child, probability, o.mutation_range, o.mutation_precision,
                      ctx.lower, ctx.upper)

    def _new_child(self, ctx: RunContext, rng: np.random.Generator, selected: np.ndarray,
                   values, archive: Archive, taken: set, tally: dict) -> np.ndarray:
        """A child whose design is neither in the archive nor among this generation's."""
        def is_new(genes):
            key = archive.key(is_high(genes, *values))
            return key not in archive and key not in taken

        for _ in range(self.options.max_tries):
            child = self._child(ctx, rng, selected)
            if is_new(child):
                break
        else:
            child = push_across(rng, child, values, is_new)
            if not is_new(child):
                tally["duplicates"] += 1  # the design space is (nearly) exhausted
        taken.add(archive.key(is_high(child, *values)))
        return child

    def _record(self, ctx: RunContext, iteration: int, pop: Population,
                rng: np.random.Generator, seed: Any, values, archive: Archive, tally: dict) -> None:
        best = pop.best()
        design = discretise(pop.genes[best], *values)
        state = {"seed": seed, "rng": rng.bit_generator.state, "population": pop.to_state(),
                 "archive": archive.to_state(), "duplicates": tally["duplicates"]}
        ctx.record(iteration, design, float(pop.objective[best]), float(pop.violation[best]),
                   optimizer_state=state)

    def _initial(self, ctx: RunContext, rng: np.random.Generator, values) -> np.ndarray:
        """``x0`` (if asked) and uniform random genes, each a different design."""
        genes = initial_genes(rng, ctx.x_current, ctx.lower, ctx.upper,
                              self.options.population, self.options.include_x0)
        seen: set[str] = set()
        for row in genes:
            if Archive.key(is_high(row, *values)) in seen:
                row[:] = push_across(rng, row, values,
                                     lambda g: Archive.key(is_high(g, *values)) not in seen)
            seen.add(Archive.key(is_high(row, *values)))
        return genes

    def saved_answer(self, ctx: RunContext):
        x, f, _ = super().saved_answer(ctx)
        state = ctx.optimizer_state
        self.last_archive = dict(state["archive"])
        return x, f, self._info(state["seed"], len(state["archive"]), int(state.get("duplicates", 0)))

    @staticmethod
    def _info(seed, distinct: int, duplicates: int) -> dict:
        return {"seed": seed, "distinct_designs": distinct, "duplicates": duplicates}

    def _solve(self, problem: Any, ctx: RunContext, max_iter: int, seed) -> Outcome:
        values = discrete_values(problem, ctx)
        if ctx.saved is None:
            # An unseeded run draws its seed and saves it, so it can be repeated.
            seed = int(np.random.SeedSequence().entropy) if seed is None else int(seed)
            rng, archive, tally = np.random.default_rng(seed), Archive(), {"duplicates": 0}
            pop = self._evaluate(ctx, self._initial(ctx, rng, values), values, archive)
            self._record(ctx, 0, pop, rng, seed, values, archive, tally)
        else:
            saved = ctx.optimizer_state
            seed, rng = saved["seed"], _rng_from_state(saved["rng"])
            pop = Population.from_state(saved["population"], problem.n)
            archive = Archive(saved["archive"])
            tally = {"duplicates": int(saved.get("duplicates", 0))}
        while ctx.iteration < max_iter:
            pop = self._breed(ctx, pop, rng, values, archive, tally)
            self._record(ctx, ctx.iteration + 1, pop, rng, seed, values, archive, tally)
        best = pop.best()
        self.last_archive = archive.to_state()  # what a multi-fidelity search verifies (.screened_bga)
        info = self._info(seed, len(archive), tally["duplicates"])
        return Outcome(discretise(pop.genes[best], *values), float(pop.objective[best]),
                       "max_iter", f"{ctx.iteration} generations of {self.options.population}; "
                       f"{info['distinct_designs']} distinct designs evaluated, "
                       f"{info['duplicates']} duplicates; seed {seed}", info)
