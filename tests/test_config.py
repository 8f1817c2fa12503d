"""The strict settings reader: nested dataclasses, tuples from JSON lists, one error type for unknown
keys, wrong types, values outside a Literal and the classes' own checks."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Literal

import pytest

from bronchopt.config import ConfigError, check_keys, check_literals, from_dict
from bronchopt.errors import InputError
from bronchopt.losses.pose import PoseLossConfig
from bronchopt.models.pose_net import PoseNetConfig
from bronchopt.train.encoder import EncoderTaskConfig
from bronchopt.train.loop import TrainConfig


@dataclass(frozen=True)
class Inner:
    mode: Literal["a", "b"] = "a"
    scale: float = 1.0

    def __post_init__(self) -> None:
        check_literals(self)
        if self.scale <= 0:
            raise ValueError("scale must be positive")


@dataclass(frozen=True)
class Outer:
    inner: Inner = field(default_factory=Inner)
    sizes: tuple[int, ...] = (1, 2)
    pair: tuple[float, float] = (0.5, 2.0)
    limit: int | None = None
    on: bool = True
    name: str = "x"


def test_nested_dicts_and_json_lists_come_back_as_the_dataclass():
    d = json.loads(json.dumps(asdict(Outer(inner=Inner("b", 3.0), sizes=(4, 5, 6), limit=7))))
    back = from_dict(Outer, d)
    assert back == Outer(inner=Inner("b", 3.0), sizes=(4, 5, 6), limit=7)
    assert isinstance(back.sizes, tuple) and isinstance(back.inner, Inner)
    assert from_dict(Outer, {"pair": [1, 2]}).pair == (1.0, 2.0)  # ints widen to float
    assert from_dict(Outer, {}) == Outer()
    # the shipped configs round-trip too
    for cfg in (PoseNetConfig.preset("cpu", feature_dim=192), EncoderTaskConfig(), TrainConfig(), PoseLossConfig()):
        assert from_dict(type(cfg), json.loads(json.dumps(asdict(cfg)))) == cfg


@pytest.mark.parametrize("d, match", [
    ({"inner": {"mode": "c"}}, r"Outer\.inner\.mode must be one of 'a', 'b'"),
    ({"inner": {"colour": 1}}, r"unknown Outer\.inner key\(s\): \['colour'\]"),
    ({"typo": 1}, r"unknown Outer key"),
    ({"sizes": [1, "2"]}, r"Outer\.sizes\[1\] must be an integer"),
    ({"pair": [1.0]}, r"Outer\.pair must have 2 values"),
    ({"limit": 2.5}, r"Outer\.limit"),
    ({"on": 1}, r"Outer\.on must be true or false"),
    ({"name": 3}, r"Outer\.name must be a string"),
    ({"inner": 3}, r"Outer\.inner must be a Inner settings dict"),
    ({"inner": {"scale": -1.0}}, r"Outer\.inner: scale must be positive"),
])
def test_every_misfit_is_one_error_type_naming_the_field(d, match):
    with pytest.raises(ConfigError, match=match) as e:
        from_dict(Outer, d)
    assert isinstance(e.value, InputError) and isinstance(e.value, ValueError)


def test_literals_are_checked_for_directly_built_configs_too():
    with pytest.raises(ConfigError, match=r"Inner\.mode must be one of"):
        Inner(mode="z")
    with pytest.raises(ConfigError, match="schedule"):
        TrainConfig(schedule="step")
    with pytest.raises(ConfigError, match="depth_source"):
        PoseNetConfig(depth_source="guess")


def test_check_keys_is_the_key_check_alone():
    assert check_keys(Inner, {"mode": "q"}) == {"mode": "q"}  # no type check
    with pytest.raises(ConfigError, match="unknown Inner key"):
        check_keys(Inner, {"nope": 1})


def test_registration_configs_round_trip_strictly():
    """The configs of registration (nested: pipeline -> refiner, hypotheses, verifier) load back from
    their JSON form through the one strict reader, and bad values give its one error type."""
    import json
    from dataclasses import asdict

    from bronchopt.register.pipeline import PipelineConfig
    from bronchopt.register.refiner import RefinerConfig
    from bronchopt.register.tracking import TrackingConfig

    for cfg in (PipelineConfig(), PipelineConfig.paper(), RefinerConfig(), RefinerConfig.paper(), TrackingConfig()):
        assert from_dict(type(cfg), json.loads(json.dumps(asdict(cfg)))) == cfg
    with pytest.raises(ConfigError, match="optimizer"):
        RefinerConfig(optimizer="sgd")
    with pytest.raises(ConfigError, match="smoothing"):
        TrackingConfig(smoothing="kalman")
    with pytest.raises(ConfigError):
        from_dict(PipelineConfig, {**asdict(PipelineConfig()), "outer": 2})
