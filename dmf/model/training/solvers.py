"""The objective and the jaxopt solvers that minimise it.

The main phase uses a stochastic jaxopt solver (ArmijoSGD by default); an optional final phase runs
jaxopt.LBFGS on fixed large batches.
"""
from __future__ import annotations

import functools
import warnings

import jax

from dmf.errors import DmfInputError
from dmf.model import losses
from dmf.model.training.config import TrainConfig
from dmf.model.training.pools import Pools, sample_batch

# jaxopt warns on import that it is unmaintained; it is the solver library this project is built on, so
# the warning says nothing to a user. Filtered here, where dmf imports it first, whatever the entry point.
with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message=".*JAXopt is no longer maintained.*", category=DeprecationWarning)
    import jaxopt


def split_constants(params):
    """(trainable, constants): the solvers optimise the first; the constants are closed over."""
    trainable = {k: v for k, v in params.items() if k != "constants"}
    return trainable, params["constants"]


def make_pool_objective(config: TrainConfig, constants, scale: int = 1, batch_sharding=None):
    """fun(trainable, key, progress, pools) -> (total, terms): the objective with the pools an argument, so
    that a vmap over shapes (dmf.model.training.shapes) gives each shape its own. With ``batch_sharding``
    every batch array is constrained to it (data parallelism: the points split over the devices)."""
    def fun(trainable, key, progress, pools):
        params = {**trainable, "constants": constants}
        batch = sample_batch(pools, key, config, scale)
        if batch_sharding is not None:
            batch = jax.tree_util.tree_map(lambda a: jax.lax.with_sharding_constraint(a, batch_sharding), batch)
        return losses.total_loss(params, batch, config.weights, progress)
    return fun


def make_objective(config: TrainConfig, pools: Pools, constants, scale: int = 1, batch_sharding=None):
    """fun(trainable, key, progress) -> (total, terms): the objective a jaxopt solver minimises."""
    pool_fun = make_pool_objective(config, constants, scale, batch_sharding)

    def fun(trainable, key, progress):
        return pool_fun(trainable, key, progress, pools)
    return fun


# The aux key under which `make_solver` passes the objective's value along for solvers whose state keeps
# none (jaxopt.GradientDescent), so that every solver's log has its loss.
LOSS_IN_AUX = "loss"


def _value_in_aux(fun):
    # jaxopt reads the objective's signature: the wrapper keeps fun's.
    @functools.wraps(fun)
    def with_value(*args):
        total, terms = fun(*args)
        return total, {**terms, LOSS_IN_AUX: total}
    return with_value


def state_loss_and_terms(state) -> tuple:
    """(loss, terms) of a solver state: its value (or the one `make_solver` put in its aux), and the
    objective's terms (an empty dict when the state carries none). Works on stacked (group) states too."""
    aux = getattr(state, "aux", None)
    terms = dict(aux) if isinstance(aux, dict) else {}
    in_aux = terms.pop(LOSS_IN_AUX, None)
    value = getattr(state, "value", None)
    return (in_aux if value is None else value), terms


def make_solver(config: TrainConfig, fun):
    if config.solver == "armijo":
        return jaxopt.ArmijoSGD(fun=fun, has_aux=True, momentum=config.momentum,
                                max_stepsize=config.learning_rate, maxls=30)
    if config.solver == "polyak":
        return jaxopt.PolyakSGD(fun=fun, has_aux=True, momentum=config.momentum,
                                max_stepsize=config.learning_rate)
    if config.solver == "gd":
        return jaxopt.GradientDescent(fun=_value_in_aux(fun), has_aux=True, stepsize=config.learning_rate,
                                      acceleration=False)
    raise DmfInputError(f"unknown solver {config.solver!r} (expected armijo, polyak or gd)")


LINESEARCHES = ("zoom", "backtracking", "hager-zhang")
LINESEARCH_INITS = ("increase", "max", "current")


def make_lbfgs(fun, linesearch: str = "zoom", linesearch_init: str = "increase"):
    """jaxopt.LBFGS with a history of 20 and at most 20 line-search trials per iteration. The line search is
    most of an iteration's cost (each trial is one value-and-gradient): backtracking from a unit first step
    ("max") runs ≈ 1.3 evaluations per iteration where zoom from an increased one runs ≈ 2.6–3.4
    (benchmarks.train_step, BUILD_NOTES issue 13)."""
    if linesearch not in LINESEARCHES or linesearch_init not in LINESEARCH_INITS:
        raise DmfInputError(f"unknown LBFGS line search {linesearch!r}/{linesearch_init!r} (expected one of "
                            f"{', '.join(LINESEARCHES)} and one of {', '.join(LINESEARCH_INITS)})")
    return jaxopt.LBFGS(fun=fun, has_aux=True, history_size=20, linesearch=linesearch,
                        linesearch_init=linesearch_init, maxls=20)
