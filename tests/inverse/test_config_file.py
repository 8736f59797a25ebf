"""configs/train.yaml documents every key of TrainConfig with its default value."""

from pathlib import Path

from relight import config
from relight.inverse.train import TrainConfig


def test_train_yaml_equals_the_defaults():
    path = Path(__file__).resolve().parents[2] / "configs" / "train.yaml"
    assert config.to_dict(config.load(TrainConfig, path)) == config.to_dict(TrainConfig())
