"""Malformed input, fuzzed: the CLI's argument parsing and the model loader never end in a
traceback; each gives one clear line or a ModelFileError naming the file."""

import jax
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import jaxsbw
from jaxsbw._cli import build_parser

TOKENS = [
    "simulate", "train", "reproduce", "--surface", "dry", "wet", "icy", "all", "snow", "--t1", "--dt",
    "10", "-1", "0", "nan", "inf", "1e309", "abc", "--set", "V=20", "V=", "=3", "m=-1", "--model",
    "--out", "--method", "lm", "adam", "bfgs", "--steer", "step", "zig", "--max-steps", "--", "-",
    "--n-scenarios", "--seed", "3.5", "", " ", "\x00", "é", "--shared", "--smoke",
]


@settings(
    max_examples=300,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(argv=st.lists(st.sampled_from(TOKENS), max_size=8))
def test_argument_parsing_never_tracebacks(argv, capsys):
    parser = build_parser()
    try:
        parser.parse_args(argv)
    except SystemExit as e:
        err = capsys.readouterr().err
        if e.code not in (0, None):
            assert e.code == 2
            assert len(err.strip().splitlines()) == 1, err
            assert "Traceback" not in err


@pytest.fixture(scope="module")
def model_bytes(tmp_path_factory):
    path = tmp_path_factory.mktemp("m") / "ok.mlp"
    jaxsbw.save_model(path, jaxsbw.RoadFeelMLP(key=jax.random.key(0)))
    return path.read_bytes()


@settings(max_examples=100, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_loader_rejects_every_mangled_file(model_bytes, tmp_path, data):
    kind = data.draw(st.sampled_from(["truncate", "flip", "random", "prefix"]))
    if kind == "truncate":
        content = model_bytes[: data.draw(st.integers(0, len(model_bytes) - 1))]
    elif kind == "flip":
        i = data.draw(st.integers(0, len(model_bytes) - 1))
        content = model_bytes[:i] + bytes([model_bytes[i] ^ data.draw(st.integers(1, 255))]) + model_bytes[i + 1 :]
    elif kind == "random":
        content = data.draw(st.binary(max_size=600))
    else:
        content = b"JAXSBW-ROADFEEL-MLP\n" + data.draw(st.binary(max_size=300))
    path = tmp_path / "mangled.mlp"
    path.write_bytes(content)
    with pytest.raises(jaxsbw.ModelFileError, match="mangled.mlp"):
        jaxsbw.load_model(path)


def test_loader_errors_for_missing_file_and_directory(tmp_path):
    with pytest.raises(jaxsbw.ModelFileError, match="does not exist"):
        jaxsbw.load_model(tmp_path / "absent.mlp")
    with pytest.raises(jaxsbw.ModelFileError, match="cannot be read"):
        jaxsbw.load_model(tmp_path)


CSV_TOKENS = ["t", "feedback_torque_dry", ",", "\n", "0", "0.001", "0.002", "1e309", "nan", "-", "x", " ", "#", '"', "1,2,3"]


@settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(body=st.lists(st.sampled_from(CSV_TOKENS), max_size=40), raw=st.binary(max_size=80))
def test_fit_target_loader_rejects_malformed_files(tmp_path, body, raw):
    from jaxsbw._cli.fit import read_target

    path = tmp_path / "target.csv"
    for content in ("".join(body).encode(), raw):
        path.write_bytes(content)
        # A 3-sample grid, which no malformed file of these tokens can fill correctly.
        try:
            read_target(path, ["dry"], t1=0.002, dt=0.001, ctrl_period=0.001)
        except ValueError as e:
            assert "target" in str(e)
        else:
            text = content.decode()
            assert "feedback_torque_dry" in text  # only a well-formed file may pass
