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
(default the bounds).  Fitness (minimised) is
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

from ..errors import InputError
from ..checks import Param
from . import state as st
from .options import Option
from .base import EvaluationFailed, Optimizer, Outcome, RunContext, violations


# ---------------------------------------------------------------- operators
def initial_genes(rng: np.random.Generator, x0: np.ndarray, lower: np.ndarray,
                  upper: np.ndarray, size: int, include_x0: bool) -> np.ndarray:
    """``size`` individuals uniform in the bounds; the first is ``x0`` if asked."""
    genes = lower + rng.random((size, lower.size)) * (upper - lower)
    if include_x0:
        genes[0] = x0
    return genes


def is_high(genes: np.ndarray, low_value: np.ndarray, high_value: np.ndarray) -> np.ndarray:
    """True where a gene is nearer its high discrete value (ties go low)."""
    return np.abs(genes - low_value) > np.abs(genes - high_value)


def discretise(genes: np.ndarray, low_value: np.ndarray, high_value: np.ndarray) -> np.ndarray:
    """Round each gene to the nearer of its two discrete values (ties go low)."""
    return np.where(is_high(genes, low_value, high_value), high_value, low_value)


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


class Archive:
    """Every discrete design evaluated in the run: key -> (objective, sum, max violation).

    A design is evaluated once per run; this also makes the analysis count of a
    resumed run equal to that of an uninterrupted one (no dependence on what
    the problem happens to have cached).  Keys are the packed high/low bits.
    """

    def __init__(self, table: dict | None = None):
        self.table = {k: tuple(float(v) for v in vals) for k, vals in (table or {}).items()}

    @staticmethod
    def key(high_row: np.ndarray) -> str:
        return np.packbits(high_row.astype(np.uint8)).tobytes().hex()

    def __contains__(self, key: str) -> bool:
        return key in self.table

    def __getitem__(self, key: str) -> tuple:
        return self.table[key]

    def add(self, key: str, objective: float, total: float, worst: float) -> None:
        self.table[key] = (float(objective), float(total), float(worst))

    def to_state(self) -> dict:
        return {k: list(v) for k, v in self.table.items()}


def _rng_from_state(state: dict) -> np.random.Generator:
    bit_gen = getattr(np.random, state["bit_generator"])()
    bit_gen.state = state
    return np.random.Generator(bit_gen)


# ---------------------------------------------------------------- optimiser
class BreederGA(Optimizer):
    """Breeder genetic algorithm on discrete (two-valued) designs."""

    name = "bga"
    default_max_iter = 200
    uses_seed = True
    evaluates_batches = True

    @dataclass(frozen=True)
    class Options:
        """Breeder GA settings (defaults: MODEL.md section 8 / the thesis).

        population: lambda. truncation: T. elites: individuals kept unchanged.
        d: recombination extension. mutation_probability: per gene, None = 1/N.
        mutation_range: rho, fraction of (upper - lower). mutation_precision: k.
        penalty: weight of the summed constraint violation in the fitness.
        include_x0: seed the initial population with x0.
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
    def _discrete_values(self, problem: Any, ctx: RunContext):
        values = getattr(problem, "discrete_values", None)
        if values is None:
            return ctx.lower, ctx.upper
        lo, hi = (np.broadcast_to(np.asarray(v, float), (problem.n,)) for v in values)
        return np.minimum(lo, hi), np.maximum(lo, hi)

    def _evaluate(self, ctx: RunContext, genes: np.ndarray, values, archive: "Archive"
                  ) -> Population:
        """Evaluate the discrete designs of ``genes``: new designs in one f_many call."""
        high = is_high(genes, *values)
        keys = [archive.key(row) for row in high]
        new = list(dict.fromkeys(k for k in keys if k not in archive))  # unique, in order
        if new:
            rows = np.array([high[keys.index(k)] for k in new])
            designs = np.where(rows, values[1], values[0])
            objective = ctx.f_many(designs)
            for key, x, f in zip(new, designs, objective):
                archive.add(key, f, *self._violation(ctx, x))
        table = np.array([archive[k] for k in keys]).reshape(len(keys), 3)
        objective, total, worst = table.T
        fitness = np.where(np.isfinite(objective), objective + self.options.penalty * total, np.inf)
        return Population(genes, objective, worst, fitness)

    @staticmethod
    def _violation(ctx: RunContext, x: np.ndarray) -> tuple[float, float]:
        """(sum, max) of the constraint violations at ``x``; inf if they cannot be evaluated."""
        if not ctx.constraints:
            return 0.0, 0.0
        try:
            v = violations(ctx.cons(x), ctx.c_lower, ctx.c_upper)
        except EvaluationFailed:
            return np.inf, np.inf
        return float(v.sum()), float(v.max())

    # -- generations -------------------------------------------------------------
    def _breed(self, ctx: RunContext, pop: Population, rng: np.random.Generator,
               values, archive: Archive) -> Population:
        """One generation: truncation, elitism, recombination, mutation, evaluation."""
        o = self.options
        # Ties (common: many genotypes round to one design) are broken at random,
        # otherwise the same few genotypes are always selected and diversity dies.
        order = np.lexsort((rng.random(pop.fitness.size), pop.fitness))
        selected = order[:truncation_count(o.population, o.truncation)]
        n_children = o.population - o.elites
        first, second = draw_parent_pairs(rng, selected.size, n_children)
        children = recombine(rng, pop.genes[selected[first]], pop.genes[selected[second]],
                             o.d, ctx.lower, ctx.upper)
        probability = o.mutation_probability or 1.0 / ctx.lower.size
        children = mutate(rng, children, probability, o.mutation_range,
                          o.mutation_precision, ctx.lower, ctx.upper)
        children = self._evaluate(ctx, children, values, archive)
        return Population.concat(pop.take(order[:o.elites]), children)

    def _record(self, ctx: RunContext, iteration: int, pop: Population,
                rng: np.random.Generator, seed: Any, values, archive: Archive) -> None:
        best = pop.best()
        design = discretise(pop.genes[best], *values)
        state = {"seed": seed, "rng": rng.bit_generator.state, "population": pop.to_state(),
                 "archive": archive.to_state()}
        ctx.record(iteration, design, float(pop.objective[best]), float(pop.violation[best]),
                   optimizer_state=state)

    def _solve(self, problem: Any, ctx: RunContext, max_iter: int, seed) -> Outcome:
        values = self._discrete_values(problem, ctx)
        if ctx.saved is None:
            # An unseeded run draws its seed and saves it, so it can be repeated.
            seed = int(np.random.SeedSequence().entropy) if seed is None else int(seed)
            rng, archive = np.random.default_rng(seed), Archive()
            genes = initial_genes(rng, ctx.x_current, ctx.lower, ctx.upper,
                                  self.options.population, self.options.include_x0)
            pop = self._evaluate(ctx, genes, values, archive)
            self._record(ctx, 0, pop, rng, seed, values, archive)
        else:
            saved = ctx.optimizer_state
            seed, rng = saved["seed"], _rng_from_state(saved["rng"])
            pop = Population.from_state(saved["population"], problem.n)
            archive = Archive(saved["archive"])
        while ctx.iteration < max_iter:
            pop = self._breed(ctx, pop, rng, values, archive)
            self._record(ctx, ctx.iteration + 1, pop, rng, seed, values, archive)
        best = pop.best()
        return Outcome(discretise(pop.genes[best], *values), float(pop.objective[best]),
                       "max_iter", f"{ctx.iteration} generations of {self.options.population}; "
                       f"seed {seed}")
