"""``llmi3d serve`` argument handling: flags override the environment, the default model."""

from __future__ import annotations

import argparse
import os

import pytest

from service import cli


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    cli.add_serve_command(parser.add_subparsers())
    return parser.parse_args(["serve", *argv])


@pytest.fixture
def environ(monkeypatch) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("LLMI3D_")}
    monkeypatch.setattr(os, "environ", env)
    return env


def test_flags_override_the_environment(environ):
    environ["LLMI3D_MAX_BATCH_SIZE"] = "3"
    environ["LLMI3D_MAX_QUEUE"] = "7"
    settings = cli.export_settings(
        parse("--max-batch-size", "16", "--model", "small", "--port", "9001")
    )
    assert settings.max_batch_size == 16  # flag beats env
    assert settings.max_queue == 7  # env kept where no flag was given
    assert (settings.model, settings.port) == ("small", 9001)
    assert environ["LLMI3D_MAX_BATCH_SIZE"] == "16"  # what uvicorn's factory will read


def test_bool_flags(environ):
    assert cli.export_settings(parse("--allow-image-urls")).allow_image_urls is True
    assert cli.export_settings(parse("--no-allow-image-urls")).allow_image_urls is False


def test_bad_flag_value_is_a_validation_error(environ):
    with pytest.raises(ValueError, match="max_wait_ms"):
        cli.export_settings(parse("--max-wait-ms", "-1"))


def test_no_model_serves_default_or_falls_back_to_tiny(environ, monkeypatch, tmp_path, caplog):
    monkeypatch.setattr(cli, "DEFAULT_CHECKPOINT", tmp_path)
    assert cli.export_settings(parse()).model == "tiny"
    assert "tiny" in caplog.text
    del environ["LLMI3D_MODEL"]
    (tmp_path / "default.safetensors").write_bytes(b"")
    assert cli.export_settings(parse()).model == "default"


def test_env_model_is_kept_without_a_flag(environ):
    environ["LLMI3D_MODEL"] = "small"
    assert cli.export_settings(parse()).model == "small"


def test_run_refuses_an_invalid_setting_before_starting(environ, caplog):
    assert cli.run(parse("--max-batch-size", "0")) == 2
    assert "max_batch_size" in caplog.text


def test_the_chat_idle_timeout_comes_from_the_environment_and_is_finite(environ):
    from pydantic import ValidationError

    from service.settings import Settings

    environ["LLMI3D_CHAT_IDLE_TIMEOUT_S"] = "42"
    assert cli.export_settings(parse()).chat_idle_timeout_s == 42
    with pytest.raises(ValidationError, match="finite"):
        Settings(chat_idle_timeout_s=float("inf"))  # session.created could not say it in JSON
