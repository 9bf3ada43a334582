"""The examples in chosen public docstrings run (``doctest``) and show what they print."""

import doctest
import io

import pytest

import tpsn_jax as tj
from tpsn_jax import clouds, datasets

FUNCTIONS = {
    "register": tj.register,
    "tps_rpm_bij": tj.tps_rpm_bij,
    "fit_tps": tj.fit_tps,
    "fit_tpsn": tj.fit_tpsn,
    "dtw": tj.dtw,
    "clouds.bucket_size": clouds.bucket_size,
    "clouds.with_normals": clouds.with_normals,
    "datasets.perturbed_copy": datasets.perturbed_copy,
}


@pytest.mark.parametrize("name", list(FUNCTIONS))
def test_docstring_examples(name):
    fn = FUNCTIONS[name]
    found = doctest.DocTestFinder(recurse=False).find(fn, name)
    examples = sum(len(t.examples) for t in found)
    assert examples >= 2, f"{name} has no doctest"
    out = io.StringIO()
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    for test in found:
        runner.run(test, out=out.write)
    result = runner.summarize(verbose=False)
    assert result.failed == 0 and result.attempted == examples, out.getvalue()
