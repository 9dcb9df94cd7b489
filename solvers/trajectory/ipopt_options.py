"""What ``collocation.casadi_options`` may hold: a schema of data, checked without building anything.

The setting reaches ``casadi.nlpsol(..., "ipopt", ...)``, and CasADi's options can run code or touch
files: ``jit`` with ``compiler = "shell"`` and ``jit_options.compiler`` runs a command, IPOPT's
``output_file`` truncates a file, ``option_file_name``, ``hsllib`` and ``pardisolib`` open or load
files.  A sweep spec or a run folder someone sends you carries settings, so the setting is an
allow-list: IPOPT's numerical, iteration and printing options (``"ipopt.<name>"``) with their types
and ranges, and CasADi's ``print_time``.  Anything else is refused, by a check that reads the table
alone: it builds no solver and opens no file (the solver is built when the case runs, with options
this check has passed)."""

from __future__ import annotations

import math

INF = math.inf

#: IPOPT options a case may set: name -> ("float" | "int", low, high, low inclusive) or a tuple of the
#: strings IPOPT accepts.  Ranges are IPOPT's own where it has one, else what makes sense for a solve
#: the harness certifies (an iteration count up to 1e6, a print level 0-12).
IPOPT = {
    # termination
    "tol": ("float", 0.0, INF, False),
    "max_iter": ("int", 0, 1_000_000, True),
    "max_cpu_time": ("float", 0.0, INF, False),
    "max_wall_time": ("float", 0.0, INF, False),
    "dual_inf_tol": ("float", 0.0, INF, False),
    "constr_viol_tol": ("float", 0.0, INF, False),
    "compl_inf_tol": ("float", 0.0, INF, False),
    "acceptable_tol": ("float", 0.0, INF, False),
    "acceptable_iter": ("int", 0, 1_000_000, True),
    "acceptable_dual_inf_tol": ("float", 0.0, INF, False),
    "acceptable_constr_viol_tol": ("float", 0.0, INF, False),
    "acceptable_compl_inf_tol": ("float", 0.0, INF, False),
    "acceptable_obj_change_tol": ("float", 0.0, INF, True),
    "diverging_iterates_tol": ("float", 0.0, INF, False),
    # barrier parameter
    "mu_strategy": ("monotone", "adaptive"),
    "mu_oracle": ("probing", "loqo", "quality-function"),
    "mu_init": ("float", 0.0, INF, False),
    "mu_min": ("float", 0.0, INF, False),
    "mu_max": ("float", 0.0, INF, False),
    "mu_target": ("float", 0.0, INF, True),
    "adaptive_mu_globalization": ("kkt-error", "obj-constr-filter", "never-monotone-mode"),
    "mehrotra_algorithm": ("yes", "no"),
    # scaling, bounds, initialisation
    "nlp_scaling_method": ("none", "user-scaling", "gradient-based", "equilibration-based"),
    "nlp_scaling_max_gradient": ("float", 0.0, INF, False),
    "obj_scaling_factor": ("float", 0.0, INF, False),  # > 0: a negative factor would make IPOPT maximise
    "bound_relax_factor": ("float", 0.0, INF, True),
    "honor_original_bounds": ("yes", "no"),
    "bound_push": ("float", 0.0, INF, False),
    "bound_frac": ("float", 0.0, 0.5, False),
    "slack_bound_push": ("float", 0.0, INF, False),
    "slack_bound_frac": ("float", 0.0, 0.5, False),
    "constr_mult_init_max": ("float", 0.0, INF, True),
    "fixed_variable_treatment": ("make_parameter", "make_parameter_nodual", "make_constraint", "relax_bounds"),
    "warm_start_init_point": ("yes", "no"),
    "warm_start_bound_push": ("float", 0.0, INF, False),
    "warm_start_bound_frac": ("float", 0.0, 0.5, False),
    "warm_start_mult_bound_push": ("float", 0.0, INF, False),
    "expect_infeasible_problem": ("yes", "no"),
    # line search and steps
    "line_search_method": ("filter", "cg-penalty", "penalty"),
    "accept_every_trial_step": ("yes", "no"),
    "max_soc": ("int", 0, 1000, True),
    "watchdog_shortened_iter_trigger": ("int", 0, 1_000_000, True),
    "tiny_step_tol": ("float", 0.0, INF, True),
    # Hessian and linear algebra (MUMPS: the linear solver CasADi ships; others load libraries)
    "hessian_approximation": ("exact", "limited-memory"),
    "limited_memory_max_history": ("int", 0, 1000, True),
    "limited_memory_update_type": ("bfgs", "sr1"),
    "linear_solver": ("mumps",),
    "mumps_pivtol": ("float", 0.0, 1.0, True),
    "mumps_pivtolmax": ("float", 0.0, 1.0, True),
    "mumps_mem_percent": ("int", 0, 5000, True),  # IPOPT's default is 1000
    "mumps_pivot_order": ("int", 0, 7, True),
    "mumps_permuting_scaling": ("int", 0, 7, True),
    "mumps_scaling": ("int", -2, 77, True),
    "check_derivatives_for_naninf": ("yes", "no"),
    # printing (to the console only: output_file is not here)
    "print_level": ("int", 0, 12, True),
    "print_frequency_iter": ("int", 1, 1_000_000, True),
    "print_timing_statistics": ("yes", "no"),
    "print_user_options": ("yes", "no"),
    "sb": ("yes", "no"),
}

#: CasADi's own (plugin-independent) options a case may set.
CASADI = {"print_time": "bool", "record_time": "bool"}

#: Why well-known options that are not in the schema are refused (for the message).
REFUSED = {
    "ipopt.output_file": "it names a file IPOPT writes",
    "ipopt.option_file_name": "it names a file IPOPT reads",
    "ipopt.hsllib": "it names a library IPOPT loads",
    "ipopt.pardisolib": "it names a library IPOPT loads",
    "jit": "it compiles and runs code",
    "compiler": "it names a compiler CasADi runs",
    "jit_options": "it configures the compiler CasADi runs",
    "jit_name": "it names a file CasADi writes",
    "jit_temp_suffix": "it configures files CasADi writes",
    "jit_cleanup": "it configures files CasADi writes",
    "jit_serialize": "it configures files CasADi writes",
    "monitor": "it prints CasADi's internals",
    "iteration_callback": "it calls code",
    "ipopt": "give IPOPT's options one by one, as 'ipopt.<name>'",
}


def allowed_names() -> list[str]:
    return sorted(CASADI) + [f"ipopt.{name}" for name in sorted(IPOPT)]


def _check_value(key: str, value, rule) -> None:
    if rule == "bool":
        if not isinstance(value, bool):
            raise ValueError(f"casadi_options '{key}' = {value!r}: expected true or false")
        return
    if isinstance(rule[0], str) and rule[0] in ("float", "int") and len(rule) == 4:
        kind, low, high, low_inclusive = rule
        wanted = "an integer" if kind == "int" else "a number"
        if isinstance(value, bool) or not isinstance(value, int if kind == "int" else (int, float)):
            raise ValueError(f"casadi_options '{key}' = {value!r}: expected {wanted}")
        try:
            finite = math.isfinite(value)
        except OverflowError:
            finite = False
        if not finite:
            raise ValueError(f"casadi_options '{key}' = {str(value)[:20]}: expected a finite number")
        above = value >= low if low_inclusive else value > low
        if not (above and value <= high):
            low_sign = ">=" if low_inclusive else ">"
            span = f"{low_sign} {low:g}" + (f" and <= {high:g}" if high < INF else "")
            raise ValueError(f"casadi_options '{key}' = {value!r}: must be {span}")
        return
    if not isinstance(value, str) or value not in rule:
        raise ValueError(f"casadi_options '{key}' = {value!r}: expected one of {', '.join(rule)}")


def check_casadi_options(options) -> dict:
    """``options`` checked as data against the schema (a ValueError naming the first key that fails);
    returns them as they are.  Builds nothing and opens nothing."""
    if not isinstance(options, dict):
        raise ValueError(f"casadi_options must be a table of option names, got {type(options).__name__}")
    for key, value in options.items():
        if not isinstance(key, str):
            raise ValueError(f"casadi_options: option names are strings, got {key!r}")
        if key in REFUSED:
            raise ValueError(f"casadi_options '{key}' is refused: {REFUSED[key]} (settings are data: "
                             f"docs/sweeps-and-studies.md, 'What a spec or run folder you were sent can do')")
        if key in CASADI:
            _check_value(key, value, CASADI[key])
            continue
        head, dot, name = key.partition(".")
        if head == "ipopt" and dot and name in IPOPT:
            _check_value(key, value, IPOPT[name])
            continue
        raise ValueError(f"casadi_options '{key}' is not an option this suite passes to CasADi's IPOPT "
                         f"(allowed: {', '.join(allowed_names())})")
    return options
