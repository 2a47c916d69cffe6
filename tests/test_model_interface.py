"""The one model interface (#15): every planner the loop can run implements
`resad_jax.model.interface.PlannerModel` with the same method signatures, and the factory picks the
implementation from the config."""

import dataclasses
import inspect

import pytest

from resad_jax.model import factory, interface
from resad_jax.model.ego_mlp import EgoStatusMLPModel
from resad_jax.model.resad import ResADModel

from train_helpers import FakeModel, tiny_config


def _required_params(fn):
    """Parameter (name, kind) pairs without `self` and without extra defaulted ones an implementation may add."""
    return [(p.name, p.kind) for p in inspect.signature(fn).parameters.values() if p.name != "self"]


@pytest.mark.parametrize("cls", [ResADModel, EgoStatusMLPModel, FakeModel])
def test_implementations_follow_the_interface(cls):
    model = cls(tiny_config())
    assert isinstance(model, interface.PlannerModel)
    for name in interface.REQUIRED:
        want = _required_params(getattr(interface.PlannerModel, name))
        got = _required_params(getattr(cls, name))
        # an implementation may add trailing parameters with defaults (the stand-in's sample(config=None))
        extra = [p for p in inspect.signature(getattr(cls, name)).parameters.values()
                 if p.name not in {n for n, _ in want} and p.name != "self"]
        assert all(p.default is not inspect.Parameter.empty for p in extra), (cls.__name__, name, extra)
        assert [g for g in got if g[0] in {n for n, _ in want}] == want, (cls.__name__, name, got, want)


def test_a_missing_method_is_not_a_planner():
    class NoRank:
        init = train_forward = encode = sample = plan = plan_from_context = lambda self, *a, **k: None

    assert not isinstance(NoRank(), interface.PlannerModel)


def test_factory_picks_the_implementation_from_the_config():
    c = tiny_config()
    assert type(factory.default_model(c)) is ResADModel
    mlp = dataclasses.replace(c, model=dataclasses.replace(c.model, trajectory_head="ego_mlp"))
    assert type(factory.default_model(mlp)) is EgoStatusMLPModel
    assert factory.default_model(c).config is c
