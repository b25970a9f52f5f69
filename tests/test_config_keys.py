"""Config keys declared once, in their agents' modules: read from the source without importing them,
resolved through named layers whose errors name the field, and explained by `hiqc config --explain`."""

import importlib
import re

import pytest

from hiqc.cli import main
from hiqc.config_keys import POSITIVE, SHARED_KEYS, Key, keys_of
from hiqc.errors import HiqcError
from hiqc.registry import METHODS, Declared, Layer, resolution, resolve

ENV = "pointmaze-large-navigate-v0"


@pytest.mark.parametrize("method", list(METHODS))
def test_keys_read_from_the_source_are_the_ones_the_module_declares(method):
    module = METHODS[method].agent.split(".")[0]
    assert keys_of(module) == importlib.import_module(f"hiqc.agents.{module}").KEYS


def test_a_key_declared_twice_for_one_method_is_refused():
    with pytest.raises(ValueError, match="'lr' is declared twice"):
        Declared.of(SHARED_KEYS + (Key("lr", 1e-3, POSITIVE, "again"),))
    with pytest.raises(TypeError, match="'rate'"):
        Key("rate", 0.5, None, "a number without a range")


def test_orders_between_keys_are_checked_where_the_method_has_both():
    with pytest.raises(HiqcError, match=r"'policy_horizon' \(30\) must be <= 'critic_horizon' \(25\): the policy's"):
        resolve("dqc", ENV, {"policy_horizon": 30})
    with pytest.raises(HiqcError, match=r"'chunk_size' \(30\) must be <= 'subgoal_steps' \(25\): a chunk"):
        resolve("hiqc", ENV, {"chunk_size": 30})
    assert resolve("qc", ENV, {"chunk_size": 30})["chunk_size"] == 30  # QC has no subgoal


def test_layers_apply_in_order_and_their_errors_name_the_field():
    resolved = resolution("hiql", ENV, Layer("overrides", {"lr": 1e-3, "expectile": 0.8}), Layer("grid", {"lr": 1e-2}))
    assert (resolved.config["lr"], resolved.sources["lr"]) == (1e-2, "grid")
    assert (resolved.config["expectile"], resolved.sources["expectile"]) == (0.8, "overrides")
    reserved = {"seed": "the spec's 'seeds'"}
    cases = [
        ((Layer("grid", {"seed": 1}),), "grid.seed: set through the spec's 'seeds', not as an override"),
        ((Layer("grid", {"expectile": 2}),), "grid.expectile: config key 'expectile' must be in (0, 1), got 2.0"),
        (({"method": "gcbc"},), "config key 'method': set through --method, not as an override"),
        (({"learning_rate": 1},), "unknown config key 'learning_rate' for method 'hiql'; allowed: actor_geom_sample"),
        ((Layer("overrides", {"expectile": 0.8}), {"log_every": 7}), "the overrides of hiql on"),
    ]
    for layers, message in cases:
        with pytest.raises(HiqcError) as err:
            resolve("hiql", ENV, *layers, reserved=reserved)
        assert str(err.value).startswith(message), str(err.value)


def test_config_explain_gives_each_keys_value_source_and_meaning(capsys):
    dataset_id = "cube-triple-play-v0"
    code = main(["config", "--method", "qc", "--env", dataset_id, "--set", "lr=0.001", "--explain"])
    lines = capsys.readouterr().out.splitlines()
    # Columns are separated by two spaces or more; a meaning has single spaces only.
    rows = {cells[0]: cells[1:] for cells in (re.split(r"\s{2,}", line) for line in lines)}
    assert code == 0 and rows.pop("key") == ["value", "set by", "meaning"]
    assert set(rows) == set(resolve("qc", dataset_id))
    assert rows["lr"] == ["0.001", "override", "Adam's learning rate"]
    assert rows["discount"][:2] == ["0.999", "method default"]
    assert rows["q_agg"][:2] == ['"min"', "paper, cube"]
    assert rows["env"][:2] == ['"cube-triple-play-v0"', "--env"]
    assert rows["batch_size"] == ["1024", "default", "transitions per gradient step"]
