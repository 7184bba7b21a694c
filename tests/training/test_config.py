"""Settings: TOML + CLI precedence, unknown keys, validation messages."""

from __future__ import annotations

import pytest

from apex_pong.config import TrainConfig, config_from_dict, dump_toml, load_toml, resolve_config


def test_defaults_validate():
    cfg = TrainConfig().validate()
    assert cfg.algo == "dqn" and cfg.num_actors == 0


def test_toml_then_cli_precedence(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('algo = "noisy"\n[replay]\nreplay_capacity = 5000\nbatch_size = 32\n')
    cfg = resolve_config(path, {"batch_size": 16})
    assert cfg.algo == "noisy"
    assert cfg.replay_capacity == 5000
    assert cfg.batch_size == 16  # the flag wins over the file


def test_dump_roundtrip(tmp_path):
    cfg = TrainConfig(algo="noisy", hidden=[64, 32], refraction_speed=0.5, env_preset="half-speed")
    path = tmp_path / "config.toml"
    path.write_text(dump_toml(cfg))
    again = config_from_dict(load_toml(path))
    assert again == cfg


def test_unknown_key_is_an_error(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("learning_rate = 0.1\n")
    with pytest.raises(ValueError, match=r"unknown setting.*learning_rate"):
        resolve_config(path, {})


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        resolve_config(tmp_path / "nope.toml", {})
    bad = tmp_path / "bad.toml"
    bad.write_text("algo = \n")
    with pytest.raises(ValueError, match="not valid TOML"):
        resolve_config(bad, {})


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("algo", "ppo", r"algo='ppo' is not allowed; allowed: dqn, noisy"),
        ("obs", "ram", r"obs='ram'"),
        ("env_preset", "deep-sea", r"env_preset='deep-sea'"),
        ("num_actors", -1, r"num_actors=-1 .*>= 0"),
        ("envs", 0, r"envs=0 .*>= 1"),
        ("sample_batches", 0, r"sample_batches=0 .*>= 1"),
        ("sample_batches", 17, r"sample_batches=17 .*\[1, 16\]"),
        ("gamma", 1.5, r"gamma=1.5 .*\[0.0, 1.0\]"),
        ("lr", 0.0, r"lr=0.0 .*> 0"),
        ("refraction_speed", -1.0, r"refraction_speed=-1.0 .*> 0"),
        ("metrics_port", 70000, r"metrics_port=70000 .*0..65535"),
        ("hidden", [], r"hidden=\[\]"),
        ("device", "tpu", r"device='tpu'"),
        ("precision", "fp8", r"precision='fp8'"),
    ],
)
def test_bad_values_name_value_and_range(key, value, message):
    with pytest.raises(ValueError, match=message):
        config_from_dict({key: value}).validate()


def test_env_kwargs_follow_preset_and_override():
    kwargs = TrainConfig(env_preset="half-speed").env_kwargs()
    assert kwargs["refraction_speed"] == pytest.approx(0.5)
    kwargs = TrainConfig(env_preset="baseline", refraction_speed=1.7).env_kwargs()
    assert kwargs["refraction_speed"] == pytest.approx(1.7)
    assert TrainConfig(env_preset="changing").env_kwargs()["medium"] == "random_walk"


@pytest.mark.parametrize(
    "url", ["redis://127.0.0.1:6379/0", "rediss://cache:6380/1", "unix:///tmp/redis.sock"]
)
def test_redis_urls_that_validate(url):
    assert TrainConfig(redis_url=url).validate().redis_url == url


@pytest.mark.parametrize("url", ["http://127.0.0.1:6379", "127.0.0.1:6379", ""])
def test_redis_urls_that_do_not(url):
    with pytest.raises(ValueError, match=r"redis_url=.*allowed: redis://HOST:PORT/DB"):
        TrainConfig(redis_url=url).validate()


# ---------------------------------------------------------------- env knobs (issue 9, 0d)
def test_env_knobs_are_settings_passed_to_the_env():
    cfg = TrainConfig(
        env_preset="changing", medium_sigma=0.05, layer=[0.3, 0.7], opponent_speed=0.02, opponent_noise=0.5
    ).validate()
    kwargs = cfg.env_kwargs()
    assert kwargs["medium_sigma"] == pytest.approx(0.05)
    assert tuple(kwargs["layer"]) == pytest.approx((0.3, 0.7))
    assert kwargs["opponent_speed"] == pytest.approx(0.02)
    assert kwargs["opponent_noise"] == pytest.approx(0.5)
    # Another preset (e.g. an evaluation elsewhere) keeps the same env knobs.
    other = cfg.env_kwargs("baseline")
    assert other["medium_sigma"] == pytest.approx(0.05) and other["medium"] == "static"


def test_env_knobs_default_to_the_envs_own_defaults():
    from apex_pong.envs import DEFAULTS

    kwargs = TrainConfig().env_kwargs()
    for key in ("medium_sigma", "opponent_speed", "opponent_noise"):
        assert kwargs[key] == DEFAULTS[key]
    assert tuple(kwargs["layer"]) == tuple(DEFAULTS["layer"])


def test_unknown_key_suggests_the_closest_name(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("lr_rate = 0.1\n")
    with pytest.raises(ValueError, match=r"unknown setting 'lr_rate'; did you mean `lr`\?$") as info:
        resolve_config(path, {})
    assert "batch_size" not in str(info.value)  # not the list of every key
    with pytest.raises(ValueError, match=r"did you mean `batch_size`"):
        config_from_dict({"batchsize": 3})


def test_unknown_toml_section_is_an_error(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[algorthm]\nalgo = 'noisy'\n")
    with pytest.raises(ValueError, match=r"unknown section \[algorthm\]; did you mean \[algorithm\]\?"):
        resolve_config(path, {})


def test_every_group_of_the_field_metadata_is_a_known_section(tmp_path):
    """The sections dump_toml writes (one per field group) are read back: derived, not listed."""
    from dataclasses import fields

    from apex_pong.config import known_sections

    groups = {f.metadata["group"].replace(" ", "_") for f in fields(TrainConfig)}
    assert groups <= known_sections()
    path = tmp_path / "c.toml"
    path.write_text(dump_toml(TrainConfig(lr=1e-3)))
    assert resolve_config(path, {}).lr == 1e-3


def test_nested_tables_and_duplicates_are_refused(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[replay.more]\nreplay_capacity = 5000\n")
    with pytest.raises(ValueError, match=r"\[replay.more\] is a table"):
        resolve_config(path, {})
    path.write_text("lr = 0.1\n[learning_rule]\nlr = 0.2\n")
    with pytest.raises(ValueError, match=r"'lr' is given twice"):
        resolve_config(path, {})


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("medium_sigma", 1.5, r"medium_sigma=1.5 .*\[0.0, 1.0\]"),
        ("medium_sigma", -0.1, r"medium_sigma=-0.1"),
        ("opponent_speed", 0.0, r"opponent_speed=0.0 .*\(0.0, 1.0\]"),
        ("opponent_noise", 11.0, r"opponent_noise=11.0 .*\[0.0, 10.0\]"),
        ("layer", [0.6, 0.4], r"layer=.*x0 >= x1"),
        ("layer", [0.2], r"layer=\[0.2\].*pair"),
        ("layer", [-0.1, 0.5], r"layer x0=-0.1"),
    ],
)
def test_bad_env_knobs_name_value_and_range(key, value, message):
    with pytest.raises(ValueError, match=message):
        config_from_dict({key: value}).validate()


def test_env_group_is_written_as_env_table_and_old_environment_tables_still_load(tmp_path):
    from apex_pong.config import tomllib

    cfg = TrainConfig(medium_sigma=0.04, layer=[0.35, 0.65])
    data = tomllib.loads(dump_toml(cfg))
    assert "env" in data and "environment" not in data
    assert data["env"]["medium_sigma"] == pytest.approx(0.04)
    assert data["env"]["layer"] == pytest.approx([0.35, 0.65])
    old = tmp_path / "old.toml"
    old.write_text('[environment]\nobs = "state"\nenv_preset = "half-speed"\nenvs = 4\n')
    again = resolve_config(old, {})
    assert again.env_preset == "half-speed" and again.envs == 4


def test_env_knobs_are_cli_flags():
    from apex_pong.cli import build_parser

    args = build_parser().parse_args(
        ["train", "--medium-sigma", "0.03", "--layer", "0.3,0.6", "--opponent-speed", "0.02",
         "--opponent-noise", "0.7"]
    )  # fmt: skip
    assert args.medium_sigma == pytest.approx(0.03)
    assert args.layer == pytest.approx([0.3, 0.6])
    assert args.opponent_speed == pytest.approx(0.02)
    assert args.opponent_noise == pytest.approx(0.7)


def test_layer_flag_that_is_not_two_numbers_exits_2(capsys):
    from apex_pong.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["train", "--layer", "0.3;0.6"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "layer" in err[0]


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("dueling", "yes", r"dueling='yes' has the wrong type; allowed: true or false"),
        ("envs", 2.5, r"envs=2.5 has the wrong type; allowed: an integer"),
        ("envs", True, r"envs=True has the wrong type"),
        ("lr", "fast", r"lr='fast' has the wrong type; allowed: a number"),
        ("metrics_host", 5, r"metrics_host=5 has the wrong type; allowed: a string"),
        ("ray_address", 6379, r"ray_address=6379 has the wrong type; allowed: a string \(or unset\)"),
        ("hidden", 64, r"hidden=64 has the wrong type; allowed: a list"),
    ],
)
def test_wrong_types_are_named(key, value, message):
    with pytest.raises(ValueError, match=message):
        config_from_dict({key: value})


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"replay_capacity": 32, "batch_size": 64, "learning_starts": 0}, r"replay_capacity=32 .*>= 64"),
        ({"replay_capacity": 1000, "learning_starts": 2000}, r"replay_capacity=1000 .*>= 2000"),
        (
            {"replay_capacity": 100, "learning_starts": 10, "num_actors": 2, "replay_shards": 4},
            r"replay_capacity=100 .*>= 256 .*4 replay shards",
        ),
    ],
)
def test_replay_too_small_to_learn_is_refused(values, message):
    with pytest.raises(ValueError, match=message):
        config_from_dict(values).validate()
