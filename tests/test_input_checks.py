"""Input checks: every numeric key's range from one declaration, NaN and infinity refused wherever a
number is read, non-empty hidden_dims, repeated YAML keys, and a storage path that cannot be written;
each one line with exit status 2, nothing written."""

import json
import math
import socket
import time

import pytest
import yaml

from hiqc import yaml_safe
from hiqc.cli import main
from hiqc.config_keys import Range
from hiqc.errors import HiqcError
from hiqc.registry import METHODS, resolve
from orchestration.sweep import parse_spec

ENV = "pointmaze-large-navigate-v0"
# Key names that say "a probability, expectile, quantile or rate".
BOUNDED_WORDS = ("_p_", "expectile", "quantile", "rate", "discount", "lr")


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def spec_text(**fields) -> str:
    spec = {"name": "checks", "methods": ["hiql"], "environments": [ENV], "seeds": [0], **fields}
    return yaml.safe_dump(spec, sort_keys=False)


def test_every_numeric_key_of_every_method_has_a_declared_range():
    for method in METHODS:
        keys = METHODS[method].declared.keys
        for key, value in resolve(method, ENV).items():
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                assert isinstance(keys[key].allowed, Range), (method, key)
                assert value in keys[key].allowed, (method, key, value)
            if any(word in key for word in BOUNDED_WORDS):
                assert isinstance(keys[key].allowed, Range), (method, key)


@pytest.mark.parametrize(
    "method, key, value",
    [
        ("hiql", "expectile", 1.5),
        ("hiql", "expectile", -3),
        ("gciql", "expectile", 1.0),
        ("gciql", "expectile", 0),
        ("hiqc", "low_expectile", 1.2),
        ("qc", "backup_quantile", 1.5),
        ("dqc", "distill_expectile", -0.1),
        ("gcbc", "value_p_cur", 1.5),
        ("gcbc", "target_rate", 0.0),
        ("gcbc", "lr", -1e-4),
        ("crl", "alpha", -1.0),
        ("gcbc", "discount", 1.0),
        ("gcbc", "batch_size", 0),
    ],
)
def test_out_of_range_values_are_refused_for_every_method(method, key, value):
    with pytest.raises(HiqcError, match=rf"config key '{key}' must be"):
        resolve(method, ENV, {key: value})


@pytest.mark.parametrize("text", [".nan", ".inf", "-.inf", "1e999"])
def test_nan_and_infinity_are_refused_by_set_and_config(capsys, text):
    code, out, err = run(capsys, "config", "--method", "gcbc", "--env", ENV, "--set", f"lr={text}")
    assert code == 2 and out == "" and err.count("\n") == 1
    assert "--set lr" in err and "not a finite number" in err
    with pytest.raises(HiqcError, match="expected a finite number"):
        resolve("gcbc", ENV, {"lr": math.nan if "nan" in text else math.inf})


@pytest.mark.parametrize(
    "fields, where",
    [
        ({"overrides": {"lr": float("nan")}}, "at line 9"),
        ({"grid": {"lr": [0.001, float("inf")]}}, "at line 11"),
        ({"resources": {"cpu": float("inf")}}, "at line 9"),
    ],
)
def test_nan_and_infinity_are_refused_in_a_spec(fields, where):
    with pytest.raises(HiqcError, match="not a finite number") as err:
        parse_spec(spec_text(**fields), "spec.yaml")
    assert str(err.value).startswith(f"spec.yaml: {where}")


def test_hidden_dims_must_be_non_empty(capsys):
    code, _, err = run(capsys, "config", "--method", "gcbc", "--env", ENV, "--set", "hidden_dims=[]")
    assert code == 2 and "expected a non-empty list of positive integers" in err
    with pytest.raises(HiqcError, match="overrides.hidden_dims: .*non-empty"):
        parse_spec(spec_text(overrides={"hidden_dims": []}), "spec.yaml")


def test_a_repeated_key_names_the_key_and_both_lines():
    text = (
        "name: twice\nmethods: [gcbc]\nseeds: [0]\nenvironments: [pointmaze-large-navigate-v0]\n"
        "overrides:\n  lr: 0.001\n  batch_size: 64\n  lr: 0.01\n"
    )
    with pytest.raises(HiqcError) as err:
        parse_spec(text, "twice.yaml")
    assert str(err.value) == "twice.yaml: at line 8, column 3: key 'lr' is repeated (lines 6 and 8); write it once"
    with pytest.raises(yaml.YAMLError):
        yaml_safe.load("a: 1\na: 2\n")
    # Merge keys are not repetitions.
    assert yaml_safe.load("base: &b {x: 1}\nmerged:\n  <<: *b\n  y: 2\n")["merged"] == {"x": 1, "y": 2}


def test_unwritable_storage_is_one_line_before_anything_starts(capsys, tmp_path):
    spec = tmp_path / "nope.yaml"
    spec.write_text(spec_text(storage="/proc/nope"))
    code, out, err = run(capsys, "sweep", "run", str(spec))
    assert code == 2 and err.count("\n") == 1, err
    assert "storage: cannot create or write the sweep directory /proc/nope/checks" in err
    assert "running on" not in out


DEEP = 3000  # far past Python's recursion limit


@pytest.mark.parametrize(
    "value",
    [
        "[" * DEEP + "]" * DEEP,
        "{a: " * DEEP + "1" + "}" * DEEP,
        "\n" + "".join("  " * level + "a:\n" for level in range(2, DEEP + 2)) + "  " * (DEEP + 2) + "1",
        # Each alias nests the one before 20 levels deeper: nesting counts an alias where it is used.
        "[" + ", ".join(f"&a{i} " + "[" * 20 + (f"*a{i - 1}" if i else "1") + "]" * 20 for i in range(3)) + "]",
    ],
    ids=["lists", "flow maps", "block maps", "aliases"],
)
def test_yaml_nested_too_deep_is_one_line_naming_the_file(capsys, tmp_path, value):
    spec = tmp_path / "deep.yaml"
    spec.write_text(spec_text().replace("seeds:", f"overrides:\n  hidden_dims: {value}\nseeds:"))
    code, out, err = run(capsys, "sweep", "validate", str(spec))
    assert code == 2 and out == "" and err.count("\n") == 1, err[-3000:]
    assert err.startswith(f"hiqc: error: {spec}: at line ") and "nested more than 32 levels deep" in err, err
    code, out, err = run(capsys, "config", "--method", "gcbc", "--env", ENV, "--set", f"hidden_dims={value}")
    assert code == 2 and out == "" and err.count("\n") == 1 and len(err) < 200, err[-3000:]
    assert err.startswith("hiqc: error: --set hidden_dims: ") and "nested more than 32 levels deep" in err, err


def test_yaml_nesting_up_to_the_limit_and_an_alias_inside_its_own_collection():
    assert yaml_safe.load("[" * yaml_safe.MAX_NESTING + "]" * yaml_safe.MAX_NESTING) is not None
    with pytest.raises(yaml.YAMLError, match="alias \\*a is inside the collection it names"):
        yaml_safe.load("x: &a [1, *a]")


@pytest.fixture
def silent_server():
    """An address that accepts TCP connections and never answers: their handshakes complete in the
    listening socket's backlog, and nothing reads them."""
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        yield "http://127.0.0.1:%d" % listener.getsockname()[1]


def closed_port_url() -> str:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return "http://127.0.0.1:%d" % sock.getsockname()[1]


def test_a_tracking_server_that_does_not_answer_is_one_line_before_anything_starts(capsys, tmp_path, silent_server):
    """Every command that is given a tracking server asks it first: a closed port and a listener that
    never answers are one line naming where the URI came from, within the check's timeout, with nothing
    started or written."""
    from orchestration.tracking import ANSWER_TIMEOUT_S

    closed = closed_port_url()
    storage = tmp_path / "sweeps"
    # A sweep found by its name, whose record names the server it was tracked at.
    (storage / "recorded").mkdir(parents=True)
    (storage / "recorded" / "spec.yaml").write_text(spec_text(name="recorded"))
    (storage / "recorded" / "sweep.json").write_text(json.dumps({"tracking_uri": closed}))
    record = f"tracking_uri in {storage / 'recorded' / 'sweep.json'}"
    spec = tmp_path / "tracked.yaml"
    cases = [
        (silent_server, ["sweep", "run", str(spec)], "mlflow.tracking_uri", "no answer within"),
        (closed, ["sweep", "run", str(spec)], "mlflow.tracking_uri", "Connection refused"),
        (closed, ["sweep", "run", str(spec), "--tracking-uri", closed], "--tracking-uri", "Connection refused"),
        (closed, ["sweep", "resume", "recorded", "--storage", str(storage)], record, "Connection refused"),
        (closed, ["sweep", "status", "recorded", "--storage", str(storage)], record, "Connection refused"),
        (closed, ["report", "recorded", "--storage", str(storage)], record, "Connection refused"),
        (closed, ["compare", "recorded", "--storage", str(storage), "--methods", "hiql,gcbc"], record, "refused"),
        (silent_server, ["report", "--experiment", "x", "--tracking-uri", silent_server], "tracking URI", "no answer"),
    ]
    for uri, argv, source, reason in cases:
        spec.write_text(spec_text(name="tracked", storage=str(storage), mlflow={"tracking_uri": uri}))
        start = time.monotonic()
        code, out, err = run(capsys, *argv)
        assert time.monotonic() - start < ANSWER_TIMEOUT_S + 15, argv
        assert code == 2 and out == "" and err.count("\n") == 1, (argv, out + err)
        assert err.startswith(f"hiqc: error: {source}: no MLflow tracking server answers at {uri} ("), (argv, err)
        assert reason in err, (argv, err)
    # (The storage check before it made the sweep's directory, and wrote nothing there.)
    assert list((storage / "tracked").iterdir()) == []
    assert sorted(path.name for path in (storage / "recorded").iterdir()) == ["spec.yaml", "sweep.json"]
