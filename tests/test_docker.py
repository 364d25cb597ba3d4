"""docker/: the compose file is valid (with the docker CLI where it exists) and runs real commands."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")

REPO = Path(__file__).resolve().parents[1]
DOCKER = REPO / "docker"
COMPOSE = DOCKER / "compose.yaml"


def compose_cli() -> list[str] | None:
    """`docker compose` (v2 plugin) or `docker-compose`, when it runs here; None otherwise."""
    if shutil.which("docker"):
        r = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True, timeout=30)
        if r.returncode == 0:
            return ["docker", "compose"]
    if shutil.which("docker-compose"):
        r = subprocess.run(["docker-compose", "version"], capture_output=True, text=True, timeout=30)
        if r.returncode == 0:
            return ["docker-compose"]
    return None


def services() -> dict:
    return yaml.safe_load(COMPOSE.read_text())["services"]


def subparser(name: str):
    from offboard.cli import build_parser

    parser = build_parser()
    action = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    choices = action.choices
    assert isinstance(choices, dict)  # a subparsers action maps names to parsers
    return choices[name]


@pytest.mark.timeout(60)
def test_docker_compose_config_validates():
    cli = compose_cli()
    if cli is None:
        why = "docker CLI not installed" if not shutil.which("docker") else \
            "docker CLI present but without the compose plugin (docker compose) or docker-compose"
        pytest.skip(why)
    r = subprocess.run([*cli, "-f", str(COMPOSE), "config"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    resolved = yaml.safe_load(r.stdout)
    assert set(resolved["services"]) == {"mosquitto", "sim", "agent"}


def test_compose_wires_broker_sim_and_agent():
    s = services()
    assert set(s) == {"mosquitto", "sim", "agent"}
    assert s["mosquitto"]["image"].startswith("eclipse-mosquitto:")
    conf_mount = next(v for v in s["mosquitto"]["volumes"] if "mosquitto.conf" in v)
    conf = (DOCKER / conf_mount.split(":")[0]).resolve()
    text = conf.read_text()
    assert "listener 1883" in text and "allow_anonymous true" in text  # mosquitto 2 is local-only without it
    for name in ("sim", "agent"):
        build = s[name]["build"]
        context = (DOCKER / build["context"]).resolve()
        assert context == REPO and (context / build["dockerfile"]).is_file()
        assert s[name]["image"] == s["sim"]["image"]  # one image for both
    assert s["agent"]["network_mode"] == "service:sim"  # sim and agent meet on 127.0.0.1
    assert s["agent"]["depends_on"]["mosquitto"]["condition"] == "service_healthy"
    agent = s["agent"]["command"]
    assert agent[:4] == ["offboard", "fly", "--connect", "udpin:0.0.0.0:14540"]
    assert agent[agent.index("--mqtt") + 1] == "mqtt://mosquitto:1883"
    assert s["sim"]["command"][:3] == ["python", "-m", "sim"]


def test_dockerfile_installs_the_package_with_mqtt():
    text = (DOCKER / "Dockerfile").read_text()
    froms = [line.split()[1] for line in text.splitlines() if line.startswith("FROM ")]
    assert froms and all(f == "python:3.11-slim" for f in froms)
    assert 'pip wheel --wheel-dir /wheels ".[mqtt]"' in text and '"tubeflight[mqtt]"' in text
    copied = " ".join(line for line in text.splitlines() if line.startswith("COPY "))
    for path in ("pyproject.toml", "README.md", "sets", "offboard", "sim"):
        assert path in copied and (REPO / path).exists(), path


def test_sim_command_in_compose_parses_with_the_simulators_own_parser():
    from sim.__main__ import build_parser  # the test may import both sides; the packages never do

    args = build_parser().parse_args(services()["sim"]["command"][3:])
    assert args.autopilot == "px4"


def test_agent_command_in_compose_parses_with_offboard_fly():
    fly = subparser("fly")
    options = {o for a in fly._actions for o in a.option_strings}
    if "--mqtt" not in options:
        pytest.skip("offboard fly has no --mqtt option yet (offboard.mqtt.add_mqtt_arguments adds it)")
    args = fly.parse_args(services()["agent"]["command"][2:])
    from offboard.mqtt.bridge import config_from_args

    cfg = config_from_args(args)
    assert (cfg.host, cfg.port, cfg.prefix) == ("mosquitto", 1883, "tubeflight")
