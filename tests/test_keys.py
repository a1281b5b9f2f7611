import pytest

from actaim2 import keys


def test_validation_keys_are_recognised():
    assert keys.is_validation_key(keys.GT_QPOS)
    assert keys.is_validation_key(keys.GT_QLIMITS)
    assert not keys.is_validation_key(keys.RGB)
    assert not keys.is_validation_key(keys.AGENT_QPOS)


def test_assert_no_validation_keys_names_the_owner_and_key():
    keys.assert_no_validation_keys([keys.RGB, keys.DEPTH, keys.AGENT_QPOS])
    with pytest.raises(ValueError, match=r"RandomSampler lists the validation-only key \('validation', 'object_qpos'\)"):
        keys.assert_no_validation_keys([keys.RGB, keys.GT_QPOS], owner="RandomSampler")
