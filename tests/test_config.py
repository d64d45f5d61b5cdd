import pytest

from dimctrl.config import (
    DynaConfig,
    EnsembleConfig,
    FitConfig,
    ModelConfig,
    SACConfig,
    TrainConfig,
    field_docs,
    from_dict,
    to_dict,
)


def test_round_trip_through_dict():
    dyna = DynaConfig(model=ModelConfig("paper", inputs=("s", "a")), fit=FitConfig(max_epochs=3))
    cfg = TrainConfig(steps=123, sac=SACConfig(hidden=(64, 32), lr=1e-3), dyna=dyna)
    assert from_dict(TrainConfig, to_dict(cfg)) == cfg


def test_unknown_field_is_named():
    with pytest.raises(ValueError, match=r"unknown TrainConfig field.*bogus"):
        from_dict(TrainConfig, {"bogus": 1})


@pytest.mark.parametrize(
    ("cls", "kwargs", "field"),
    [
        (TrainConfig, {"steps": 0}, "steps"),
        (TrainConfig, {"device": "tpu"}, "device"),
        (TrainConfig, {"algo": "ppo"}, "algo"),
        (SACConfig, {"gamma": 1.5}, "gamma"),
        (SACConfig, {"tau": 0.0}, "tau"),
        (SACConfig, {"lr": -1.0}, "lr"),
        (DynaConfig, {"real_ratio": 1.5}, "real_ratio"),
        (DynaConfig, {"prior": "oracle"}, "prior"),
        (FitConfig, {"holdout": 1.0}, "holdout"),
        (FitConfig, {"patience": 0}, "patience"),
    ],
)
def test_invalid_values_name_the_field(cls, kwargs, field):
    with pytest.raises(ValueError, match=f"'{field}'"):
        cls(**kwargs)


def test_every_field_is_documented():
    for cls in (TrainConfig, SACConfig, DynaConfig, ModelConfig, FitConfig, EnsembleConfig):
        docs = field_docs(cls)
        missing = [f for f in cls.__dataclass_fields__ if f not in docs]
        assert not missing, f"{cls.__name__} fields without docstring: {missing}"


@pytest.mark.parametrize(
    ("cls", "kwargs", "message"),
    [
        (FitConfig, {"lr": float("nan")}, "'lr' must be a finite number, got nan"),
        (FitConfig, {"max_epochs": 2.5}, "'max_epochs' must be an integer, got 2.5"),
        (TrainConfig, {"steps": True}, "'steps' must be an integer"),
        (TrainConfig, {"algo": 3}, "'algo' must be a string"),
        (SACConfig, {"hidden": (64, "x")}, "'hidden' must be a tuple of an integer"),
        (SACConfig, {"log_std_bounds": (-5.0, float("inf"))}, "'log_std_bounds'"),
        (SACConfig, {"target_entropy": float("nan")}, "'target_entropy' must be a finite number or None"),
        (ModelConfig, {"diagonal": 1}, "'diagonal' must be True or False"),
        (DynaConfig, {"model": "affine"}, "'model' must be ModelConfig"),
    ],
)
def test_every_config_refuses_values_its_annotations_do_not_allow(cls, kwargs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        cls(**kwargs)


def test_numbers_of_numpy_types_are_taken():
    import numpy as np

    assert FitConfig(lr=np.float32(1e-3), max_epochs=np.int64(3)).max_epochs == 3
