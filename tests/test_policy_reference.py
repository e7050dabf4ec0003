"""Every method and Table IV ablation reproduces its recorded loss, metrics and sampled action
chunk (tests/fixtures/policy_reference.json, made by tests/policy_reference.py).

The record pins the numbers of each configuration, so a refactor of the policy code that is
meant to change nothing shows here as a difference, case by case.
"""

import json

import numpy as np
import pytest

import policy_reference


@pytest.fixture(scope="module")
def recorded():
  return json.loads(policy_reference.FIXTURE.read_text())


def test_every_case_is_recorded(recorded):
  assert set(recorded) == set(policy_reference.CASES)


@pytest.mark.parametrize("name", sorted(policy_reference.CASES))
def test_case_matches_record(recorded, name):
  got = policy_reference.compute(name)
  want = recorded[name]
  assert set(got["metrics"]) == set(want["metrics"]), name
  np.testing.assert_allclose(got["loss"], want["loss"], rtol=2e-5, err_msg=name)
  for key, value in want["metrics"].items():
    np.testing.assert_allclose(got["metrics"][key], value, rtol=2e-5, atol=1e-6, err_msg=f"{name} {key}")
  np.testing.assert_allclose(np.asarray(got["actions"]), np.asarray(want["actions"]), rtol=1e-4, atol=2e-5, err_msg=name)
