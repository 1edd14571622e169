"""The comparison's registry (navsds.evaluation.compare.registry): the algorithms and models known by
name, a model registered by a user is run, and bad names and settings fail naming them."""

import jax.numpy as jnp
import numpy as np
import pytest

from navsds.evaluation.compare import ALGORITHMS, MODELS, AlgorithmSpec, model_builder, register_model, run_comparison
from navsds.evaluation.compare.mixture_specs import gmm_spec
from navsds.evaluation.compare.registry import resolve_algorithms


def two_clusters(n, seed):
    rng = np.random.default_rng(seed)
    z = rng.integers(0, 2, n)
    return jnp.asarray(np.array([[-3.0, 0.0], [3.0, 1.0]])[z] + rng.normal(0.0, 0.6, (n, 2)))


def test_bad_names_raise_value_error_naming_them():
    x = two_clusters(30, 0)
    with pytest.raises(ValueError, match="unknown model 'slds-nope'"):
        run_comparison("slds-nope", x)
    with pytest.raises(ValueError, match="unknown algorithm 'bogus'"):
        run_comparison("gmm", x, algorithms=["cavi", "bogus"])
    with pytest.raises(ValueError, match="'lbfgs'"):
        AlgorithmSpec("x", "svi", "lbfgs")
    with pytest.raises(ValueError, match="num_chains"):
        run_comparison("gmm", x, num_chains=0)
    with pytest.raises(ValueError, match="gmm: test"):
        gmm_spec(x, jnp.zeros((5, 3)))
    # the cGMM has no CAVI guide
    cgmm_train = (jnp.asarray(np.random.default_rng(0).normal(size=(30, 2))), x)
    with pytest.raises(ValueError, match=r"'cavi'.*'cgmm'"):
        run_comparison("cgmm", cgmm_train, algorithms=["cavi"])
    assert set(ALGORITHMS) == {"cavi", "map_em", "svi_delta", "svi_normal", "svi_lowrank", "nuts"}


def test_the_default_algorithms_are_the_models_own_in_its_order():
    spec = gmm_spec(two_clusters(30, 0))
    assert [a.name for a in resolve_algorithms(spec, None)] == list(spec.algorithms)
    own = AlgorithmSpec("adam_slow", "svi", "normal", num_steps=5)
    assert resolve_algorithms(spec, ["nuts", own]) == [ALGORITHMS["nuts"], own]
    with pytest.raises(ValueError, match="unique"):
        resolve_algorithms(spec, ["cavi", AlgorithmSpec("cavi", "map_em")])
    with pytest.raises(ValueError, match="num_steps"):
        AlgorithmSpec("x", "cavi", num_steps=0)
    with pytest.raises(ValueError, match="unknown method"):
        AlgorithmSpec("x", "laplace")


def test_a_registered_builder_is_found_by_name_and_the_builtins_are_imported_on_first_use():
    calls = []

    def builder(train, test=None, **options):
        calls.append(options)
        return gmm_spec(train, test, **options)

    register_model("gmm_copy", builder)
    try:
        assert model_builder("gmm_copy") is builder
        result = run_comparison("gmm_copy", two_clusters(30, 0), algorithms=["map_em"], cavi_steps=2,
                                model_options={"num_components": 2})
        assert calls == [{"num_components": 2}] and result["map_em"].status == "ok"
    finally:
        del MODELS["gmm_copy"]
    assert model_builder("gmm") is gmm_spec
    with pytest.raises(ValueError, match="non-empty string"):
        register_model("", builder)
