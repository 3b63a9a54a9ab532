import dataclasses

import jax
import pytest

import pamjax as pj
from pamjax.params import ParameterError, field_specs, flatten_table, parse_assignment, to_table


def test_nominal_values_match_physics_md(rig):
    # a few numbers copied from docs/model.md, each checked against the tree
    assert rig.muscle.alpha0 == 0.4386 and rig.muscle.c1 == -5729.0 and rig.muscle.c2 == 16686.0
    assert rig.geometry.pole_height == 0.70 and rig.valve.conductance == 0.38e-8 and rig.gas.supply == 0.6e6
    # every field documents its unit and origin
    for path, spec in field_specs(rig).items():
        assert spec.metadata["origin"] in ("datasheet", "fit", "est"), path
        assert spec.metadata["lo"] <= float(pj.params.get_path(rig, path)) <= spec.metadata["hi"], path


def test_override_by_path_changes_only_that_leaf(rig):
    new = pj.with_overrides(rig, {"muscle.alpha0": "0.45"})
    assert new.muscle.alpha0 == 0.45
    diff = [p for p, v in to_table(new).items() if v != to_table(rig)[p]]
    assert diff == ["muscle.alpha0"]
    assert rig.muscle.alpha0 == 0.4386  # frozen, untouched


def test_unknown_path_suggests_closest(rig):
    with pytest.raises(ParameterError, match=r"unknown parameter 'muscle.alpa0'.*muscle.alpha0"):
        pj.with_overrides(rig, {"muscle.alpa0": 0.4})


@pytest.mark.parametrize(
    "value, pattern", [(3.0, r"outside the allowed range \[0.05, 1.2\] rad"), ("abc", "not a number"), (float("nan"), "outside")]
)
def test_bad_values_name_field_and_range(rig, value, pattern):
    with pytest.raises(ParameterError, match=pattern) as e:
        pj.with_overrides(rig, {"muscle.alpha0": value})
    assert "muscle.alpha0" in str(e.value)


def test_cross_field_validation(rig):
    with pytest.raises(ParameterError, match="laminar_ratio"):
        pj.with_overrides(rig, {"valve.critical_ratio": 0.95, "valve.laminar_ratio": 0.93})


def test_toml_tables_flatten_to_paths():
    assert flatten_table({"muscle": {"alpha0": 0.4, "k": 1.0}, "gains": {"k": 3}}) == {
        "muscle.alpha0": 0.4,
        "muscle.k": 1.0,
        "gains.k": 3,
    }
    assert parse_assignment("muscle.alpha0 = 0.45") == ("muscle.alpha0", "0.45")
    with pytest.raises(ParameterError, match="path=value"):
        parse_assignment("muscle.alpha0")


def test_rig_is_a_pytree_of_floats(rig):
    leaves = jax.tree_util.tree_leaves(rig)
    assert len(leaves) == len(field_specs(rig))
    doubled = jax.tree.map(lambda x: 2 * x, rig)
    assert doubled.body.mass == 16.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        rig.body.mass = 1.0  # type: ignore[misc]
