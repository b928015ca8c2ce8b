"""The public core API carries runnable examples, and the test command runs them."""

import doctest

import pytest

import evidential_fusion as ef

PUBLIC_WITH_EXAMPLES = [
    ef.NIG, ef.StudentTPredictive, ef.UncertaintyDecomposition, ef.uncertainty_decomposition, ef.moe_nig, ef.MoNIG,
    ef.NIGActivation, ef.NIGHead, ef.CostVolumeNIGHead, ef.EvidentialLoss, ef.nig_nll, ef.evidence_regularizer,
    ef.register_backbone, ef.EvidentialFusion, ef.create_model, ef.list_models,
]


@pytest.mark.parametrize("obj", PUBLIC_WITH_EXAMPLES, ids=lambda o: o.__name__)
def test_public_api_has_an_example(obj):
    tests = doctest.DocTestFinder(recurse=False).find(obj, module=False, globs={})
    assert tests and tests[0].examples, f"{obj.__name__} has no runnable Example: block"
    assert "Example:" in obj.__doc__


def test_pytest_runs_the_package_doctests(request):
    assert request.config.option.doctestmodules  # what this very run does, read from pytest itself
    assert "evidential_fusion" in request.config.getini("testpaths")
