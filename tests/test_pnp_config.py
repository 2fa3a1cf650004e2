"""eprogdr.pnp.config: the Huber threshold reaches every place the cost is evaluated, and only it."""

import dataclasses

import pytest

from eprogdr.errors import InputError
from eprogdr.pnp.config import MAX_RELATIVE_DELTA, PnPConfig, layer_options, solver_options
from eprogdr.pnp.layer import EProPnPOptions
from eprogdr.pnp.levenberg_marquardt import LMOptions
from eprogdr.pnp.solve import SolverOptions


def test_the_default_is_epro_pnps_cost():
    assert PnPConfig().relative_delta == LMOptions().relative_delta == 0.1
    assert layer_options(PnPConfig()) == EProPnPOptions()
    assert solver_options(PnPConfig()) == SolverOptions()


def test_the_threshold_reaches_the_training_solve_and_inference_and_nothing_else():
    base = EProPnPOptions()
    got = layer_options(PnPConfig(relative_delta=0.4), base)
    assert got.lm.relative_delta == 0.4
    assert got.inference.solver.lm.relative_delta == 0.4
    # Everything but the threshold is the base's: the training LM keeps its 5 iterations, inference its
    # 3 Gauss-Newton steps.
    assert dataclasses.replace(got.lm, relative_delta=0.1) == base.lm
    assert got.lm.num_iter == 5
    restored = dataclasses.replace(
        got,
        lm=base.lm,
        inference=dataclasses.replace(got.inference, solver=base.inference.solver),
    )
    assert restored == base


def test_solver_options_keep_the_base_solvers_other_settings():
    base = SolverOptions(rslm_proposals=8, seed=3, lm=LMOptions(num_iter=10))
    got = solver_options(PnPConfig(relative_delta=2.0), base)
    assert got.lm == LMOptions(num_iter=10, relative_delta=2.0)
    assert dataclasses.replace(got, lm=base.lm) == base


@pytest.mark.parametrize("value", [0, -0.1, float("nan"), float("inf"), MAX_RELATIVE_DELTA * 2, True, "0.4"])
def test_a_bad_threshold_names_the_field(value):
    with pytest.raises(InputError, match=r"^relative_delta: expected a number in \(0, 1e\+06\]") as info:
        PnPConfig(relative_delta=value)
    assert info.value.field == "relative_delta"


def test_the_gaussian_limit_is_accepted():
    assert PnPConfig(relative_delta=MAX_RELATIVE_DELTA).relative_delta == MAX_RELATIVE_DELTA
    assert PnPConfig(relative_delta=1).relative_delta == 1
