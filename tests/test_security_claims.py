"""The code-level claims of SECURITY.md, checked against the package's source."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "apex_pong"
SOURCES = sorted(PACKAGE.rglob("*.py"))


def _calls(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            yield node


def _name(func: ast.AST) -> str:
    if isinstance(func, ast.Attribute):
        return f"{_name(func.value)}.{func.attr}"
    if isinstance(func, ast.Name):
        return func.id
    return "?"


@pytest.fixture(scope="module")
def trees():
    return {p: ast.parse(p.read_text(), filename=str(p)) for p in SOURCES}


def test_security_md_exists_and_names_what_it_claims():
    text = (ROOT / "SECURITY.md").read_text()
    for claim in ("127.0.0.1", "token", "weights_only=True", "msgpack", "Reporting a problem"):
        assert claim in text


def test_no_unpickling_anywhere_in_the_package(trees):
    banned = {"pickle.loads", "pickle.load", "cloudpickle.loads", "dill.loads", "marshal.loads"}
    banned |= {"pickle.Unpickler", "shelve.open", "numpy.load", "np.load"}
    found = [f"{p.relative_to(ROOT)}:{c.lineno} {_name(c.func)}" for p, t in trees.items() for c in _calls(t)
             if _name(c.func) in banned]  # fmt: skip
    assert not found


def test_torch_load_is_always_weights_only(trees):
    loads = [(p, c) for p, t in trees.items() for c in _calls(t) if _name(c.func).endswith("torch.load")]
    assert loads, "the checkpoint loader is expected to use torch.load"
    for path, call in loads:
        kw = {k.arg: k.value for k in call.keywords}
        value = kw.get("weights_only")
        assert isinstance(value, ast.Constant) and value.value is True, f"{path}:{call.lineno}"


def test_msgpack_never_decodes_extension_types_into_objects(trees):
    for path, tree in trees.items():
        for call in _calls(tree):
            if _name(call.func).endswith("unpackb"):
                names = {k.arg for k in call.keywords}
                assert "ext_hook" not in names and "object_hook" not in names, f"{path}:{call.lineno}"


def test_servers_default_to_loopback():
    from apex_pong.config import TrainConfig

    assert TrainConfig().metrics_host == "127.0.0.1"
    runner = (PACKAGE / "apex" / "session.py").read_text()
    assert "include_dashboard=False" in runner and "_node_ip_address=LOOPBACK" in runner


COMPOSE_FILES = [ROOT / "docker-compose.yml", *sorted((ROOT / "deploy").rglob("*.yml"))]
LOOPBACK_HOSTS = ("127.0.0.1", "${APEX_PUBLISH_HOST:-127.0.0.1}")


def _compose(path: Path) -> dict:
    import yaml

    return yaml.safe_load(path.read_text()) or {}


def test_compose_publishes_only_on_loopback():
    """Every published port of every compose file names its host address: 127.0.0.1, or
    APEX_PUBLISH_HOST whose default is 127.0.0.1; the main file does not publish the Ray
    dashboard (only deploy/compose/ray-dashboard.yml does, with `cluster up --ray-dashboard`)."""
    published = []
    for path in COMPOSE_FILES:
        for name, service in (_compose(path).get("services") or {}).items():
            for port in service.get("ports") or []:
                text = str(port)
                published.append((path.name, name, text))
                assert text.startswith(tuple(f"{h}:" for h in LOOPBACK_HOSTS)), (path.name, name, text)
    assert len(published) >= 4, published
    main = _compose(ROOT / "docker-compose.yml")["services"]
    assert not [p for p in main["ray-head"].get("ports", []) if str(p).endswith(":8265")]
    assert main["ray-head"]["environment"]["RAY_DASHBOARD_HOST"] == "${RAY_DASHBOARD_HOST:-127.0.0.1}"


def test_compose_requires_the_three_secrets_and_has_no_default_password():
    """RAY_AUTH_TOKEN, REDIS_PASSWORD and GRAFANA_ADMIN_PASSWORD use compose's ``${VAR:?...}``
    (compose refuses to start without them): no fallback value anywhere."""
    text = (ROOT / "docker-compose.yml").read_text()
    for secret in ("RAY_AUTH_TOKEN", "REDIS_PASSWORD", "GRAFANA_ADMIN_PASSWORD"):
        uses = re.findall(r"\$\{" + secret + r"(:?[-?])?[^}]*\}", text)
        assert uses and all(op == ":?" for op in uses), (secret, uses)
    grafana = _compose(ROOT / "docker-compose.yml")["services"]["grafana"]["environment"]
    assert grafana["GF_SECURITY_ADMIN_PASSWORD"].startswith("${GRAFANA_ADMIN_PASSWORD:?")
    assert grafana["GF_USERS_ALLOW_SIGN_UP"] == "false"


def test_compose_redis_requires_its_password_with_protected_mode_on():
    redis = _compose(ROOT / "docker-compose.yml")["services"]["redis"]
    command = " ".join(redis["command"]) if isinstance(redis["command"], list) else redis["command"]
    assert "requirepass" in command and "$$REDIS_PASSWORD" in command
    assert "--protected-mode yes" in command and "--protected-mode no" not in command
    assert "ports" not in redis  # reachable inside the compose network only
    assert "REDISCLI_AUTH" in " ".join(redis["healthcheck"]["test"])
    # The trainer's URL carries no password (it reads REDIS_PASSWORD), so none is saved with the run.
    head = _compose(ROOT / "docker-compose.yml")["services"]["ray-head"]["environment"]
    assert "@" not in head["APEX_REDIS_URL"] and head["REDIS_PASSWORD"].startswith("${REDIS_PASSWORD:?")


def test_local_ray_gets_a_random_token_of_its_own(trees):
    """session._run_token sets RAY_AUTH_MODE=token and a secrets.token_hex(32) token (read from
    its source: calling it would change the Ray settings of this test process)."""
    tree = trees[PACKAGE / "apex" / "session.py"]
    func = next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == "_run_token")
    source = ast.unparse(func)
    assert "os.environ['RAY_AUTH_MODE'] = 'token'" in source
    assert "secrets.token_hex(32)" in source
