"""compose.yaml and the Dockerfile, checked without a Docker engine: structure, token from the environment,
the two sites wired to each other, and every command accepted by the real ``telecath`` parser."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

from app.cli import build_parser

ROOT = Path(__file__).resolve().parents[2]


def test_compose_runs_two_linked_sites_with_the_token_from_the_environment() -> None:
    doc = yaml.safe_load((ROOT / "compose.yaml").read_text())
    services = {name: svc for name, svc in doc["services"].items() if "profiles" not in svc}  # the default pair
    assert set(services) == {"surgery", "operation"}
    surgery, operation = services["surgery"], services["operation"]
    assert surgery["build"] == "." and surgery["image"] == operation["image"]
    for svc in (surgery, operation):
        token = svc["environment"]["TELECATH_LINK_TOKEN"]
        assert re.fullmatch(r"\$\{TELECATH_LINK_TOKEN:\?.+\}", token), "the token must come from the environment"
        args = build_parser().parse_args(svc["command"])
        assert args.func is not None and args.host == "0.0.0.0"
    s_args = build_parser().parse_args(surgery["command"])
    o_args = build_parser().parse_args(operation["command"])
    assert s_args.command == "surgery-site" and o_args.command == "operation-site"
    assert o_args.surgery == f"ws://surgery:{s_args.port}"
    assert str(s_args.port) in surgery["expose"] and "ports" not in surgery  # not published outside
    assert operation["ports"] == [f"127.0.0.1:{o_args.port}:{o_args.port}"]  # page on the host's loopback only
    assert operation["depends_on"]["surgery"]["condition"] == "service_healthy"
    assert "/healthz" in " ".join(surgery["healthcheck"]["test"])


def test_compose_broker_profile_has_nats_and_two_operation_sites_on_one_rig() -> None:
    """``docker compose --profile broker up``: the nats service (telecath broker) and two operation sites joined
    to one rig through it, each with its own port, name and recording; the credentials come from its volume."""
    services = yaml.safe_load((ROOT / "compose.yaml").read_text())["services"]
    broker = {name: svc for name, svc in services.items() if svc.get("profiles") == ["broker"]}
    assert set(broker) == {"nats", "surgery-broker", "operation-milan", "operation-lyon"}
    n_args = build_parser().parse_args(broker["nats"]["command"])
    assert n_args.command == "broker" and n_args.port == 4222 and "ports" not in broker["nats"]
    parsed = {name: build_parser().parse_args(broker[name]["command"]) for name in broker if name != "nats"}
    assert {a.broker for a in parsed.values()} == {"nats://nats:4222"} and {a.rig for a in parsed.values()} == {"rig1"}
    assert parsed["surgery-broker"].broker_credentials.endswith("/surgery.json")
    sites = [parsed["operation-milan"], parsed["operation-lyon"]]
    assert [a.site_name for a in sites] == ["milan", "lyon"] and len({a.port for a in sites}) == 2
    assert len({a.db for a in sites}) == 2 and all(a.broker_credentials.endswith("/operation.json") for a in sites)


def test_dockerfile_installs_the_package_and_runs_telecath() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert text.startswith("#") and "FROM python:3.11" in text
    assert 'ENTRYPOINT ["telecath"]' in text and "pip install ." in text
    assert re.search(r"^USER (?!root)", text, re.M), "run as a non-root user"
    for path in re.findall(r"^COPY (\S+)", text, re.M):
        assert (ROOT / path).exists(), f"Dockerfile copies {path}, which does not exist"
