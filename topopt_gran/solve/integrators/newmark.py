"""The Newmark family: implicit average acceleration and velocity Verlet in one.

    u_{n+1} = u_n + dt v_n + dt^2/2 ((1 - 2 beta) a_n + 2 beta a_{n+1})
    v_{n+1} = v_n + dt ((1 - gamma) a_n + gamma a_{n+1})
    R(a_{n+1}) = M a_{n+1} + S(u_{n+1}(a_{n+1})) = 0

With ``beta > 0`` the residual is solved by Newton on ``a_{n+1}`` with
``K2 = M + beta dt^2 K`` (sparse Cholesky). With ``beta = 0`` (velocity
Verlet / central difference, ``gamma = 1/2``) ``u_{n+1}`` does not depend on
``a_{n+1}`` and ``a_{n+1} = -M^{-1} S(u_{n+1})`` directly.

With velocity-dependent elements the residual is
``R = M a_{n+1} + S(u_{n+1}) + D(u_{n+1}, v_{n+1})`` and Newton's matrix
``K2 = M + gamma dt C + beta dt^2 K``; velocity Verlet then solves for
``a_{n+1}`` too (with ``K2 = M + dt/2 C``: for a linear damper it is the usual
``v_{n+1} = (v_p - dt/2 M^-1 S) / (1 + dt/2 M^-1 C)``), still explicit in ``u``.

The family's discrete adjoint (MODEL.md section 7), going n = N .. 1 from
``mu_{N+1} = nu_{N+1} = 0``:

    nu_n  = dF/dv_n + dt mu_{n+1} + nu_{n+1}
    K2_n lam_n = dF/da_n + beta dt^2 (dF/du_n + mu_{n+1}) + gamma dt nu_n
                 + (1 - 2 beta) dt^2/2 mu_{n+1} + (1 - gamma) dt nu_{n+1}
    mu_n  = dF/du_n - K_n lam_n + mu_{n+1}
    df/dx = dF/dx - sum_n lam_n . (dM/dx a_n + dS/dx (u_n))

and at n = 0 (u_0, v_0 given, ``M a_0 + S(u_0) = 0``):
``M lam_0 = dF/da_0 + (1 - 2 beta) dt^2/2 mu_1 + (1 - gamma) dt nu_1``.

With velocity-dependent elements (residual ``M a + S(u) + D(u, v)``, ``C_n = dD/dv``,
``K_n`` including ``dD/du``) the velocity update's multiplier picks up ``-C_n^T lam_n``
and ``K2`` its ``gamma dt C_n`` (stationarity of the Lagrangian in ``v_n`` and ``a_n``):

    nu~_n = dF/dv_n + dt mu_{n+1} + nu_{n+1}
    K2_n^T lam_n = dF/da_n + beta dt^2 (dF/du_n + mu_{n+1}) + gamma dt nu~_n + (carry as above),
                   K2_n = M + gamma dt C_n + beta dt^2 K_n
    mu_n  = dF/du_n - K_n^T lam_n + mu_{n+1},   nu_n = nu~_n - C_n^T lam_n

(for ``C = 0`` the equations above). docs/adjoint.md derives it; the tests check it against
central differences. A run that stepped in compiled blocks sweeps back in compiled blocks
too, with the same arithmetic: explicit in ``explicit_adjoint.py``, implicit (diagonal
Newton; its forward blocks and CHOLMOD fallbacks) in ``newmark_compiled.py``.

The design enters through the lumped masses and the element parameters; the sweep
returns the gradient with respect to them (a :class:`Sensitivity`).
"""
from __future__ import annotations

import numpy as np

from topopt_gran.checks import Param, check_arg
from topopt_gran.errors import ConvergenceError, InputError
from topopt_gran.solve.integrators.base import Integrator, State, acceleration
from topopt_gran.solve.integrators.linear import CholeskySolver, pcg
from topopt_gran.solve.integrators.sensitivity import Sensitivity, or_zero, sweeps_compiled


class NewmarkFamily(Integrator):
    """Newmark integrator with parameters ``beta``, ``gamma``.

    Newton options: ``rtol`` on ``|R| <= rtol |M a| + atol``, where
    ``atol = atol_factor * max(m_max v_max / dt, largest element force)`` (of the first step's
    state) is a floor in force units (``newton_floor``);
    ``max_iter`` iterations per step; ``newton`` picks the Jacobian used:

    - ``"diagonal"`` (default): ``da = -R / M``. Since ``beta dt^2 K`` is
      ~1e-3 of ``M`` in these scenes, this converges linearly at that rate and
      costs one force evaluation per iteration; if the residual falls by less
      than a factor 10 in an iteration (stiff contacts, large dt), the step
      switches to full Newton.
    - ``"full"``: ``K2 = M + beta dt^2 K`` refactorised (sparse Cholesky) every
      iteration: quadratic convergence, one factorisation per iteration.
    - ``"modified"``: ``K2`` factorised once per step and reused.

    All three converge to the same tolerance, so they give the same solution
    to within it; benchmarks/solvers.py measures their cost.

    ``guess``: where Newton starts ``a_{n+1}``: ``"previous"`` (default) at ``a_n``;
    ``"extrapolated"`` at ``3 a_n - 3 a_{n-1} + a_{n-2}`` when the run continues from the state
    this integrator returned last or was ``resume``d at (a checkpointed segment's recomputation),
    ``a_n`` otherwise (the first two steps). Both converge to the same tolerance; the
    extrapolation saves about one diagonal iteration a step (docs/solvers.md).

    ``stop``: when the diagonal Newton accepts an iterate: ``"residual"`` (default) evaluates the
    residual of every iterate and accepts the first within the tolerance; ``"predicted"`` also
    accepts the next iterate without evaluating it, once the last contraction ``theta = |R_k| /
    |R_(k-1)|`` predicts ``theta |R_k| <= PREDICTED_MARGIN * tol`` (a contraction-based stop, as
    simplified Newton's in implicit Runge-Kutta codes). That saves the evaluation that only shows
    convergence, one of a step's 3-4 force evaluations. The accepted residual is then estimated,
    not evaluated: on the sample problems it ended above the tolerance in 0-8.2 % of the steps, by at
    most 4.2x (docs/solvers.md, "The predicted stop"). The compiled loop then has no potential
    energy for those rows; an observer that needs it computes it from the states.

    ``compiled``: step in compiled blocks when every element type has compiled kernels
    (``integrators/explicit.py``, implicit with the diagonal Newton:
    ``integrators/newmark_compiled.py``; the same states); ``False`` keeps the Python step
    loop, for comparison.

    ``threads``: the explicit member's compiled runs on that many threads (one large transient on
    several cores, ``integrators/explicit_threads.py``; states equal to rounding, docs/solvers.md);
    1 (default) is the serial loop. The implicit members step on one thread.

    ``default_dt``, ``stability_constant``, ``cost_per_particle_step_s``: the facts of one
    member of the family (``NEWMARK``, ``VERLET`` below); see :class:`Integrator`. The
    workspace of a run (the Cholesky analysis, the Newton floor ``atol``, the accelerations the
    extrapolated guess needs) is kept here and reset by ``init``; the Newton iterations of each
    step travel in its state.
    """

    NEWTON_MODES = ("diagonal", "full", "modified")
    GUESSES = ("previous", "extrapolated")
    STOPS = ("residual", "predicted")
    #: ``stop="predicted"`` accepts the next iterate once ``theta |R_k| <= PREDICTED_MARGIN * tol``
    #: (a factor 2 below the tolerance: on the sample problems, 1 let up to 24 % of the steps end
    #: above it, 0.2 saved up to 40 % fewer evaluations; docs/solvers.md, "The predicted stop")
    PREDICTED_MARGIN = 0.5
    OPTIONS = ("rtol", "atol_factor", "max_iter", "newton", "compiled", "guess", "stop", "threads")
    #: the numeric Newton options' ranges (``check_arg``): a NaN, an inf or a tolerance past them would
    #: end every step at once or never
    RTOL = Param("Newton's relative tolerance, |R| <= rtol |M a| + atol", low=0.0, high=1e-2, low_open=True)
    ATOL_FACTOR = Param("Newton's floor atol as a fraction of the run's force scale", low=0.0, high=1e-3)
    MAX_ITER = Param("Newton iterations a step at most", low=1, high=10000)

    def __init__(self, beta=0.25, gamma=0.5, name="newmark", rtol=1e-10, atol_factor=1e-14,
                 max_iter=30, newton="diagonal", compiled=True, default_dt=1e-6, stability_constant=None,
                 cost_per_particle_step_s=None, guess="previous", threads=1, stop="residual"):
        self.beta, self.gamma, self.name = float(beta), float(gamma), name
        self.rtol = check_arg("rtol", rtol, float, self.RTOL)
        self.atol_factor = check_arg("atol_factor", atol_factor, float, self.ATOL_FACTOR)
        self.max_iter = check_arg("max_iter", max_iter, int, self.MAX_ITER)
        if not isinstance(newton, str) or newton not in self.NEWTON_MODES:
            raise InputError(f"newton={newton!r}: use one of {', '.join(self.NEWTON_MODES)} (the Jacobian of "
                             "Newton's iterations)")
        self.newton = newton
        if not isinstance(guess, str) or guess not in self.GUESSES:
            raise InputError(f"guess={guess!r}: use previous (Newton starts a_(n+1) at a_n) or extrapolated "
                             "(at the quadratic extrapolation of the last three accelerations)")
        self.guess = guess
        if not isinstance(stop, str) or stop not in self.STOPS:
            raise InputError(f"stop={stop!r}: use residual (Newton accepts an iterate once its residual is "
                             "within the tolerance) or predicted (also once the contraction predicts it)")
        self.stop = stop
        self.implicit = self.beta > 0.0
        self.compiled = check_arg("compiled", compiled, bool)  # compiled blocks where the elements (and ``newton``) allow
        self.threads = self.thread_count(threads)
        self.default_dt, self.stability_constant = default_dt, stability_constant
        self.cost_per_particle_step_s = cost_per_particle_step_s
        self._solver = None
        self._atol = None
        self._recent = None  # (the state returned last, the accelerations before its own, newest first)
        #: a list to log each Python-stepped Newton solve in (``_accepted``); None: no log
        self.newton_log = None

    def settings(self) -> dict:
        return {"beta": self.beta, "gamma": self.gamma, "name": self.name, "rtol": self.rtol,
                "atol_factor": self.atol_factor, "max_iter": self.max_iter, "newton": self.newton,
                "compiled": self.compiled, "default_dt": self.default_dt,
                "stability_constant": self.stability_constant,
                "cost_per_particle_step_s": self.cost_per_particle_step_s, "guess": self.guess,
                "threads": self.threads, "stop": self.stop}

    def init(self, system, u0, v0) -> State:
        self._atol = None
        self._recent = None
        return super().init(system, u0, v0)

    def recent_accelerations(self, s: State) -> list:
        """``[a_{n-1}, a_{n-2}]`` (as far as known) before state ``s``'s ``a_n`` for the extrapolated
        guess: only if ``s`` is the state this integrator returned last; else ``[]``."""
        if self.guess != "extrapolated" or self._recent is None or self._recent[0] is not s:
            return []
        return self._recent[1]

    def steps_back(self) -> int:
        """2 with the extrapolated guess (``a_{n-1}``, ``a_{n-2}``), else 0."""
        return 2 if self.implicit and self.guess == "extrapolated" else 0

    def resume(self, s: State, before: list) -> None:
        """The extrapolated guess continues from ``s`` with the accelerations ``before`` it."""
        self.remember(s, list(before))

    def remember(self, new: State, accelerations: list) -> None:
        """``new`` is the state returned last, ``accelerations`` the ones before its own."""
        if self.guess == "extrapolated":
            self._recent = (new, accelerations[:2])

    @staticmethod
    def start_guess(a: np.ndarray, before: list) -> np.ndarray:
        """Newton's start for ``a_{n+1}``: ``3 a_n - 3 a_{n-1} + a_{n-2}`` if both are known, else ``a_n``."""
        if len(before) < 2:
            return a.copy()
        return 3.0 * a - 3.0 * before[0] + before[1]

    def cholesky(self, system) -> CholeskySolver:
        if self._solver is None:
            self._solver = CholeskySolver(system)
        return self._solver

    def predictor(self, s: State, dt: float):
        """The parts of ``u_{n+1}``, ``v_{n+1}`` known before ``a_{n+1}``."""
        u_p = s.u + dt * s.v + (0.5 - self.beta) * dt * dt * s.a
        v_p = s.v + (1.0 - self.gamma) * dt * s.a
        return u_p, v_p

    def blocked(self, system) -> bool:
        """Whether runs of this integrator on ``system`` step in compiled blocks: every element
        type has compiled kernels, and the scheme is explicit or implicit with the diagonal Newton
        (``newmark_compiled.py``; ``full`` and ``modified`` factorise every step in Python)."""
        return (self.compiled and system.compiled is not None
                and (not self.implicit or self.newton == "diagonal"))

    def step_block(self, system, s: State, dt: float, n: int, buffers=None, n0: int = 0):
        """``n`` steps in one compiled call (``integrators/explicit.py``, implicit:
        ``integrators/newmark_compiled.py``)."""
        # imported here, not above: numba stays out of the registry's import (fast ``--help``)
        if self.implicit:
            from topopt_gran.solve.integrators.newmark_compiled import newmark_step_block

            return newmark_step_block(self, system, s, dt, n, buffers, n0)
        if self.threads > 1:
            from topopt_gran.solve.integrators.explicit_threads import threads_step_block

            return threads_step_block(self, system, s, dt, n, buffers, n0)
        from topopt_gran.solve.integrators.explicit import step_block

        return step_block(self, system, s, dt, n, buffers, n0)

    def advance(self, system, s: State, dt: float, n: int):
        """The compiled steps keeping only the last state (``explicit.advance_bare``, in chunks on a
        large scene: ``explicit_chunked``; implicit: ``newmark_compiled.newmark_advance_bare``)."""
        if not self.blocked(system):
            return None
        if self.implicit:
            from topopt_gran.solve.integrators.newmark_compiled import newmark_advance_bare

            return newmark_advance_bare(self, system, s, dt, n)
        if self.threads > 1:
            from topopt_gran.solve.integrators.explicit_chunked import threads_advance_bare

            return threads_advance_bare(self, system, s, dt, n)
        from topopt_gran.solve.integrators.explicit_chunked import advance_bare  # numba kept out of the registry's import

        return advance_bare(self, system, s, dt, n)

    def step_columns(self, system, s: State, dt: float, n: int, buffers, n0: int = 0):
        """Compiled blocks of selected columns (``explicit.step_columns``; implicit:
        ``newmark_compiled.newmark_step_block`` on a block of columns); None where the steps are not
        compiled."""
        if not self.blocked(system):
            return None
        if self.implicit:
            from topopt_gran.solve.integrators.newmark_compiled import newmark_step_block

            return newmark_step_block(self, system, s, dt, n, buffers, n0)
        if self.threads > 1:
            from topopt_gran.solve.integrators.explicit_threads import threads_step_columns

            return threads_step_columns(self, system, s, dt, n, buffers, n0)
        from topopt_gran.solve.integrators.explicit import step_columns  # numba kept out of the registry's import

        return step_columns(self, system, s, dt, n, buffers, n0)

    def step_values(self, system, s: State, dt: float, S, plan):
        """The explicit member's compiled loop recording ``plan``'s values (``explicit.step_values``,
        in chunks on a large scene: ``explicit_chunked``), on one thread; None for the implicit ones
        and on threads (they record by columns)."""
        if self.implicit or self.threads > 1 or not self.blocked(system):
            return None
        from topopt_gran.solve.integrators.explicit_chunked import step_values  # numba kept out of the registry's import

        last = step_values(self, system, s, dt, S, plan)
        return False if last is None else last

    def newton_floor(self, system, s: State, dt: float) -> float:
        """The run's Newton floor ``atol`` (N), set from the state of its first step: ``atol_factor``
        times the larger of the inertial force scale ``m_max v_max / dt`` and the largest element
        force. The second keeps a floor above round-off in a scene entirely at rest under a static
        load, where the first is zero and ``|R|`` never gets below the round-off of its forces."""
        if self._atol is None:
            vmax = max(np.abs(s.v).max(), 1e-30)
            inertial = system.mass.max() * vmax / dt
            loaded = max((float(np.abs(f).max(initial=0.0)) for f in system.contact_forces(s.u, s.v)), default=0.0)
            self._atol = self.atol_factor * max(inertial, loaded)
        return self._atol

    def step(self, system, s: State, dt: float) -> State:
        if not self.implicit and not system.velocity_dependent:
            u_p, v_p = self.predictor(s, dt)
            a = acceleration(system, u_p)
            return State(s.t + dt, u_p, v_p + self.gamma * dt * a, a)
        before = self.recent_accelerations(s)
        new = self.newton_step(system, s, dt, self.start_guess(s.a, before))
        self.remember(new, [s.a, *before])
        return new

    def newton_step(self, system, s: State, dt: float, a_start: np.ndarray) -> State:
        """The implicit step from ``s`` with Newton started at ``a_start`` (overwritten)."""
        u_p, v_p = self.predictor(s, dt)
        a, u, iterations = self._newton(system, u_p, s, dt, v_p, a_start)
        return State(s.t + dt, u, v_p + self.gamma * dt * a, a, iterations)

    def predicted_margin(self) -> float:
        """``PREDICTED_MARGIN`` with ``stop="predicted"``, else 0 (never predicted)."""
        return self.PREDICTED_MARGIN if self.stop == "predicted" else 0.0

    def _newton(self, system, u_p, s: State, dt: float, v_p, a):
        """Converged ``a_{n+1}`` from the start ``a`` (updated in place), the ``u_{n+1}`` of it
        (where its residual was evaluated, unless ``stop="predicted"`` accepted it unevaluated;
        with velocity-dependent elements, at ``v_{n+1} = v_p + gamma dt a_{n+1}`` too), and the
        iterations it took."""
        c = self.beta * dt * dt
        c_v = self.gamma * dt if system.velocity_dependent else 0.0
        M = system.M
        atol = self.newton_floor(system, s, dt)
        diagonal = self.newton == "diagonal"
        factored = False
        previous = np.inf
        margin = self.predicted_margin()
        for it in range(self.max_iter + 1):
            u = u_p + c * a
            v = v_p + c_v * a if c_v else None
            R, rnorm, tol = self._residual(system, a, u, v, atol)
            if rnorm <= tol:
                return self._accepted(system, s, dt, v_p, a, u, it, it + 1)
            if it == self.max_iter:
                break
            if diagonal and rnorm > 0.1 * previous:
                diagonal = False  # contraction too slow for the diagonal Jacobian
            predicted = diagonal and it > 0 and rnorm * (rnorm / previous) <= margin * tol
            previous = rnorm
            if diagonal:
                a -= R / M
                if predicted:  # theta |R| says the new iterate is within the tolerance
                    return self._accepted(system, s, dt, v_p, a, u_p + c * a, it + 1, it + 1)
                continue
            if self.newton != "modified" or not factored:
                self.cholesky(system).refactor(system.tangent_data(u, c, diag=M, v=v, c_v=c_v))
                factored = True
            a -= self._solver.solve(R)
        worst = int(np.argmax(np.abs(R)))
        raise ConvergenceError(
            f"{self.name}: Newton did not converge at t = {s.t + dt:.6e} s (step of dt = {dt:.3e} s) "
            f"after {self.max_iter} iterations: |R| = {rnorm:.3e} N, largest at particle "
            f"{worst // system.dim} (dof {worst % system.dim}). Try a smaller dt, a looser rtol "
            f"(now {self.rtol:g}), or check for near-void particles with huge stiffness-to-mass ratio."
        )

    def _accepted(self, system, s: State, dt: float, v_p, a, u, iterations: int, evaluations: int):
        """``_newton``'s ``(a, u, iterations)``. With ``newton_log`` (a list, a diagnostic) it also
        appends ``(force evaluations, |R| / tol)`` of the step, the residual of the accepted ``a``
        evaluated afresh (one more evaluation a step, kept out of the count)."""
        if self.newton_log is not None:
            v = v_p + self.gamma * dt * a if system.velocity_dependent else None
            _, rnorm, tol = self._residual(system, a, u, v, self.newton_floor(system, s, dt))
            self.newton_log.append((evaluations, float(rnorm / tol)))
        return a, u, iterations

    def _residual(self, system, a, u, v, atol: float):
        """``R = M a + S(u, v)``, ``|R|`` and the tolerance ``rtol |M a| + atol`` it is held to."""
        R = system.M * a + system.internal_force(u, v)
        return R, np.linalg.norm(R), self.rtol * np.linalg.norm(system.M * a) + atol

    def solve_K2(self, system, u: np.ndarray, dt: float, rhs: np.ndarray, v: np.ndarray | None = None) -> np.ndarray:
        """``K2^{-T} rhs`` exactly (to round-off), for the adjoint: ``K2 = M + beta dt^2 K(u)``, plus
        ``gamma dt C(u, v)`` with velocity-dependent elements.

        Preconditioned CG with ``M`` (K2 is SPD and within ~1e-3 of M here);
        sparse Cholesky if CG does not reach round-off quickly (stiff cases,
        or an indefinite exact-geometry tangent). A damped system is factorised
        directly (Cholesky; LU of the transpose if a tangent is not symmetric).
        """
        c = self.beta * dt * dt
        if system.velocity_dependent and v is not None:
            data = system.tangent_data(u, c, diag=system.M, v=v, c_v=self.gamma * dt)
            solver = self.cholesky(system)
            if not system.symmetric:
                return solver.transposed_lu_solve(data, rhs)
            solver.refactor(data)
            return solver.solve(rhs)
        if not self.implicit:
            return rhs / system.M
        if self.newton == "diagonal":
            x = pcg(lambda w: system.M * w + c * system.stiffness_product(u, w), rhs, 1.0 / system.M)
            if x is not None:
                return x
        return self.cholesky_K2(system, u, dt, rhs)

    def cholesky_K2(self, system, u: np.ndarray, dt: float, rhs: np.ndarray,
                    solver: CholeskySolver | None = None) -> np.ndarray:
        """``(M + beta dt^2 K(u))^{-1} rhs`` by sparse Cholesky (no velocity-dependent elements), with
        ``solver`` (default: the run's; a sweep whose segments are recomputed on another thread
        passes its own, since a forward step there may refactorise the run's at the same time)."""
        solver = solver or self.cholesky(system)
        solver.refactor(system.tangent_data(u, self.beta * dt * dt, diag=system.M))
        return solver.solve(rhs)

    def adjoint(self, system, history, response, dt: float) -> Sensitivity:
        """The compiled sweep where the forward run was compiled, else the step-by-step one."""
        with self.run_scope():
            return self._adjoint(system, history, response, dt)

    def _adjoint(self, system, history, response, dt: float) -> Sensitivity:
        if sweeps_compiled(self, system):
            # imported here, not above: numba stays out of the registry's import (fast ``--help``)
            if self.implicit:
                from topopt_gran.solve.integrators.newmark_compiled import newmark_compiled_adjoint

                return newmark_compiled_adjoint(system, self, history, response, dt)
            from topopt_gran.solve.integrators.explicit_adjoint import explicit_newmark_adjoint

            return explicit_newmark_adjoint(system, self, history, response, dt)
        return newmark_adjoint(system, self, history, response, dt)


def newmark_adjoint(system, integ, history, response, dt) -> Sensitivity:
    """The recursion of the module docstring, step by step from ``history.backward()``."""
    beta, gamma = integ.beta, integ.gamma
    c = beta * dt * dt
    M = system.M
    sens = Sensitivity.zeros(system)
    zero = np.zeros(system.ndof)
    mu_next, nu_next = zero, zero
    for n, s in history.backward():
        P = response.step_partials(n, s)
        sens.add_partials(P)
        gu, gv, ga = or_zero(P.gu, zero), or_zero(P.gv, zero), or_zero(P.ga, zero)
        carry = (0.5 - beta) * dt * dt * mu_next + (1.0 - gamma) * dt * nu_next
        if n == 0:
            lam = (ga + carry) / M
            Klam, _ = sens.add_residual_term(system, lam, s.u, s.a, s.v)
            sens.g_u0 = gu - Klam + mu_next
            break
        nu = gv + dt * mu_next + nu_next
        rhs = ga + c * (gu + mu_next) + gamma * dt * nu + carry
        lam = integ.solve_K2(system, s.u, dt, rhs, s.v)
        Klam, Clam = sens.add_residual_term(system, lam, s.u, s.a, s.v)
        mu = gu - Klam + mu_next
        mu_next, nu_next = mu, (nu if Clam is None else nu - Clam)
    return sens


#: Implicit average acceleration (trapezoidal rule): unconditionally stable, one Newton solve a step.
#: Default steps: docs/accuracy.md; costs: docs/solvers.md (20 x 20 packing, 762 bodies, 117 us/step).
NEWMARK = NewmarkFamily(beta=0.25, gamma=0.5, name="newmark", default_dt=1e-6,
                        cost_per_particle_step_s=117e-6 / 762)
#: Velocity Verlet (central difference): explicit, ``dt omega_max < 2``; 18.4 us/step (compiled loop).
VERLET = NewmarkFamily(beta=0.0, gamma=0.5, name="verlet", default_dt=5e-8, stability_constant=2.0,
                       cost_per_particle_step_s=18.4e-6 / 762)
