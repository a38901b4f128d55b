"""Config files and command-line overrides."""

import textwrap

import pytest

from cf2loc_jax.core import configlib
from cf2loc_jax.core.errors import InputError

CONFIG = """
import ml_collections

def get_config(arg=None):
    c = ml_collections.ConfigDict()
    c.lr = 1e-4
    c.epochs = 30
    c.name = "run"
    c.flag = True
    c.model = ml_collections.ConfigDict()
    c.model.grid = (6, 40)
    c.model.dim = 128
    c.tag = arg
    return c
"""


@pytest.fixture
def cfg_path(tmp_path):
    p = tmp_path / "exp.py"
    p.write_text(textwrap.dedent(CONFIG))
    return str(p)


def test_overrides_keep_types(cfg_path):
    c = configlib.load(cfg_path, ["--config.lr=3e-4", "--config.epochs=2", "--config.model.grid=[3, 5]",
                                  "--config.flag=false", "--config.name=12"])
    assert c.lr == 3e-4 and isinstance(c.lr, float)
    assert c.epochs == 2 and c.model.grid == (3, 5) and c.flag is False
    assert c.name == "12"  # strings stay strings


def test_int_to_float_and_arg(cfg_path):
    c = configlib.load(cfg_path + ":abc", ["config.lr=1"])
    assert c.lr == 1.0 and isinstance(c.lr, float) and c.tag == "abc"


@pytest.mark.parametrize(
    "override, message",
    [
        ("--config.lrr=1", "unknown config key config.lrr .did you mean config.lr"),
        ("--config.epochs=1.5", "expects an integer"),
        ("--config.flag=maybe", "expects true/false"),
        ("--config.model.grid=7", "expects a list"),
        ("--config.epochs", "must look like"),
    ],
)
def test_bad_overrides(cfg_path, override, message):
    with pytest.raises(InputError, match=message):
        configlib.load(cfg_path, [override])


def test_bad_files(tmp_path):
    with pytest.raises(InputError, match="not found"):
        configlib.load(tmp_path / "nope.py")
    (tmp_path / "broken.py").write_text("def get_config(:\n")
    with pytest.raises(InputError, match="cannot import config"):
        configlib.load(tmp_path / "broken.py")
    (tmp_path / "empty.py").write_text("x = 1\n")
    with pytest.raises(InputError, match="no get_config"):
        configlib.load(tmp_path / "empty.py")


def test_json_round_trip(cfg_path):
    c = configlib.load(cfg_path)
    back = configlib.from_json(configlib.to_json(c))
    assert back.lr == c.lr and list(back.model.grid) == [6, 40] and back.tag is None
