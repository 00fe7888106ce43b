"""Parameter groups: paper defaults, units, validation, namespacing and with_params."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import jaxcrash as jc


def test_defaults_are_the_papers_values():
    v, m, a = jc.VehicleParams(), jc.MRParams(), jc.AbsorberParams()
    assert float(v.M1) == 350.0 and float(v.M4) == 80.0
    assert float(v.c1b) == 2_480_317.34 and float(v.k3b) == 681_806.21
    assert float(m.c1b) == 7_482_900.0 and float(m.A) == 1107.2 and float(m.eta) == 100.0
    assert (m.voltage_min, m.voltage_max) == (0.0, 2.5)
    assert (float(a.k2), float(a.k3), float(a.c3)) == (50_000.0, 50_000.0, 75_000.0)
    assert v.M1.dtype == jnp.float64


def test_every_field_documents_its_unit():
    for group in (jc.VehicleParams, jc.MRParams, jc.AbsorberParams):
        units = group.units()
        assert set(units) == set(group.names())
        assert all(isinstance(u, str) and u for u in units.values())
    assert jc.VehicleParams.units()["c1b"] == "N s/m"
    assert jc.MRParams.units()["c1b"] == "N s/(m V)"


def test_model_units_are_namespaced():
    units = jc.ProposedModel().param_units()
    assert units["vehicle.c1b"] == "N s/m" and units["mr.c1b"] == "N s/(m V)"
    assert set(units) == set(jc.ProposedModel().param_names())


def test_names_are_namespaced():
    model = jc.ProposedModel()
    names = model.param_names()
    assert "vehicle.c1b" in names and "mr.c1b" in names
    params = model.params()
    assert float(params["vehicle.c1b"]) != float(params["mr.c1b"])
    assert len(names) == len(set(names))
    assert jc.BaseModel().param_names() == tuple(f"vehicle.{n}" for n in jc.VehicleParams.names())


@pytest.mark.parametrize(
    "group, name, value, allowed",
    [
        (jc.VehicleParams, "M2", 0.0, "> 0"),
        (jc.VehicleParams, "M4", -80.0, "> 0"),
        (jc.VehicleParams, "k1b", -1.0, ">= 0"),
        (jc.VehicleParams, "c", float("nan"), ">= 0"),
        (jc.VehicleParams, "c3b", float("inf"), ">= 0"),
        (jc.MRParams, "c0a", -5.0, ">= 0"),
        (jc.MRParams, "eta", 0.0, "> 0"),
        (jc.MRParams, "n", 0.5, ">= 1"),
        (jc.MRParams, "gamma", float("nan"), "finite"),
        (jc.AbsorberParams, "c3", -1.0, ">= 0"),
        (jc.AbsorberParams, "k2", float("nan"), ">= 0"),
    ],
)
def test_invalid_values_raise_naming_the_parameter(group, name, value, allowed):
    with pytest.raises(ValueError) as info:
        group(**{name: value})
    message = str(info.value)
    assert f"{group.group}.{name}" in message and allowed in message
    assert "\n" not in message


def test_non_numeric_value_raises():
    with pytest.raises(ValueError, match="not a number"):
        jc.AbsorberParams(c3="soft")


def test_relations_are_checked():
    with pytest.raises(ValueError, match="mr.voltage_max"):
        jc.MRParams(voltage_min=3.0, voltage_max=2.0)
    with pytest.raises(ValueError, match=r"mr.c0a \+ mr.c1a"):
        jc.MRParams(c0a=0.0, c1a=0.0)


def test_batched_leaves_are_validated_elementwise():
    ok = jc.VehicleParams(M4=jnp.array([70.0, 80.0, 95.0]))
    assert ok.M4.shape == (3,)
    with pytest.raises(ValueError, match=r"vehicle.M4 = -1.0"):
        jc.VehicleParams(M4=np.array([80.0, -1.0]))


def test_with_params_returns_a_validated_copy():
    model = jc.ProposedModel()
    changed = model.with_params({"absorber.c3": 30_000.0, "vehicle.M4": 95.0, "mr.c1b": 1e6})
    assert float(changed.absorber.c3) == 30_000.0
    assert float(changed.vehicle.M4) == 95.0
    assert float(changed.mr.c1b) == 1e6 and float(changed.vehicle.c1b) == 2_480_317.34
    assert float(model.absorber.c3) == 75_000.0  # the original is untouched
    with pytest.raises(ValueError, match="absorber.c3"):
        model.with_params({"absorber.c3": -1.0})


def test_with_params_rejects_unknown_names_listing_valid_ones():
    with pytest.raises(ValueError) as info:
        jc.ProposedModel().with_params({"absorber.c4": 1.0})
    message = str(info.value)
    assert "'absorber.c4'" in message and "absorber.c3" in message and "mr.eta" in message
    with pytest.raises(ValueError, match="valid names"):
        jc.BaseModel().with_params({"mr.c1b": 1.0})  # the base model has no MR absorber


def test_replace_keeps_units_metadata():
    fields = {f.name: f for f in dataclasses.fields(jc.AbsorberParams)}
    assert fields["c3"].metadata["unit"] == "N s/m"
