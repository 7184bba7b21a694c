"""Bad input, table-driven: every row is one bad invocation of a command (or settings file).

Each ends with exit status 2, exactly one line on stderr, no traceback, and nothing on disk
changed (every file's bytes and mtime, before and after; no file added). Rows run in process
through ``apex_pong.cli.main`` (fast); ``SUBPROCESS_ROWS`` run a few again as real processes.

To add a case, add one ``Case`` row: ``args`` may use ``{run}`` (a finished tiny run),
``{ckpt}`` (its checkpoint), ``{tmp}`` (this case's folder), ``{port}`` (a port that is in use),
``{closed}`` (a port nobody listens on) and ``{file:NAME}`` (a file the case's ``files`` make).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import hashlib
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from apex_pong.cli import main


@dataclasses.dataclass(frozen=True)
class Case:
    id: str
    args: tuple[str, ...]
    message: str  # a piece of the one stderr line
    files: tuple[tuple[str, str], ...] = ()  # (name, text): what to make in {tmp} first
    no_cuda: bool = False
    docker: str | None = None  # PATH holds only: "none" (no docker at all), "fake" (an engine that answers)


def _toml(text: str):
    return lambda path: path.write_text(text)


def _checkpoint_variant(kind: str):
    def make(path: Path, ckpt: Path) -> None:
        data = ckpt.read_bytes()
        if kind == "truncated":
            path.write_bytes(data[: len(data) // 2])
        elif kind == "garbage":
            path.write_bytes(b"\x00garbage, not a checkpoint")
        elif kind == "foreign":  # a pickle of objects other than tensors and plain data
            torch.save({"format": 1, "config": {}, "obj": collections.OrderedDict(a=Path("/x"))}, path)
        elif kind == "other-shape":
            payload = torch.load(ckpt, weights_only=True)
            payload["config"] = {**payload["config"], "hidden": [16]}
            torch.save(payload, path)
        elif kind == "other-algo":
            payload = torch.load(ckpt, weights_only=True)
            payload["config"] = {**payload["config"], "algo": "noisy"}
            torch.save(payload, path)
        elif kind == "no-learner":
            payload = torch.load(ckpt, weights_only=True)
            del payload["learner"]
            torch.save(payload, path)
        else:
            raise AssertionError(kind)

    return make


FILES = {
    "unknown_key.toml": _toml("lr_rate = 0.1\n"),
    "bad_section.toml": _toml("[algorthm]\nalgo = 'noisy'\n"),
    "wrong_type.toml": _toml("envs = 'eight'\n"),
    "wrong_bool.toml": _toml("[algorithm]\ndueling = 'yes'\n"),
    "truncated.toml": _toml("[replay]\nreplay_capacity = \n"),
    "zero_count.toml": _toml("[replay]\nbatch_size = 0\n"),
    "bad_prob.toml": _toml("epsilon0 = 1.5\n"),
}
CKPTS = ("truncated", "garbage", "foreign", "other-shape", "other-algo", "no-learner")

T = ("train", "--metrics-port", "0", "--no-progress")
HELD_CONFIG_ONLY = (("held/config.toml", 'algo = "dqn"\n'),)  # a folder with only a config.toml
R = ("train", "--resume", "{run}", "--env-steps", "9999")
E = ("eval", "--checkpoint", "{ckpt}")
FT = (*T, "--init-from", "{run}")  # fine-tuning from the finished tiny run (dqn, state, 32,32)
X = ("experiment", "fig4", "--out", "{tmp}/exp", "--budget", "smoke")
XS = ("experiment", "scaling", "--out", "{tmp}/exp", "--budget", "smoke")
P = ("export", "--checkpoint")
EPISODES = "episode,actor,reward,length,env_steps,learner_updates,medium_speed,wall_time_s\n"
PD = ("--project-dir", "{tmp}/proj")  # cluster rows: a project folder with a docker-compose.yml
C = ("cluster", "up", *PD)
CF = (*C, "--grafana-port", "{closed}", "--prometheus-port", "{closed}", "--metrics-publish-port", "{closed}")
CASES = [
    # --- train: values
    Case("algo", (*T, "--algo", "ppo"), "algo='ppo' is not allowed"),
    Case("env-steps-negative", (*T, "--env-steps", "-5"), "env_steps=-5"),
    Case("env-steps-zero", (*T, "--env-steps", "0"), "env_steps=0"),
    Case("envs-zero", (*T, "--envs", "0"), "envs=0"),
    Case("num-actors-negative", (*T, "--num-actors", "-1"), "num_actors=-1"),
    Case("speed-zero", (*T, "--refraction-speed", "0"), "refraction_speed=0.0"),
    Case("speed-negative", (*T, "--refraction-speed", "-2"), "refraction_speed=-2.0"),
    Case("gamma", (*T, "--gamma", "1.5"), "gamma=1.5"),
    Case("epsilon0", (*T, "--epsilon0", "1.2"), "epsilon0=1.2"),
    Case("beta0", (*T, "--priority-beta0", "-0.1"), "priority_beta0=-0.1"),
    Case("apex-epsilon-base", (*T, "--apex-epsilon-base", "2"), "apex_epsilon_base=2.0"),
    Case("metrics-port-range", ("train", "--metrics-port", "70000"), "metrics_port=70000"),
    Case("envs-type", (*T, "--envs", "zero"), "invalid int value"),
    Case("hidden-type", (*T, "--hidden", "64,x"), "hidden='64,x'"),
    Case("abbreviation", (*T, "--env-step", "20000"), "unrecognized arguments: --env-step"),
    Case(
        "replay-below-batch", (*T, "--replay-capacity", "10", "--learning-starts", "0"), "replay_capacity=10"
    ),
    Case("replay-below-starts", (*T, "--replay-capacity", "1000"), "learning_starts=2000"),
    Case("device-cuda", (*T, "--device", "cuda"), "no CUDA", no_cuda=True),
    Case("too-many-actors", (*T, "--num-actors", str(2 * (os.cpu_count() or 1) + 1)), "out of range on this"),
    # --- train: settings files
    Case("config-missing", (*T, "--config", "{tmp}/nope.toml"), "does not exist"),
    Case("config-unknown-key", (*T, "--config", "{file:unknown_key.toml}"), "did you mean `lr`?"),
    Case("config-section", (*T, "--config", "{file:bad_section.toml}"), "unknown section [algorthm]"),
    Case("config-wrong-type", (*T, "--config", "{file:wrong_type.toml}"), "envs='eight' has the wrong type"),
    Case("config-wrong-bool", (*T, "--config", "{file:wrong_bool.toml}"), "dueling='yes'"),
    Case("config-truncated", (*T, "--config", "{file:truncated.toml}"), "not valid TOML"),
    Case("config-zero-count", (*T, "--config", "{file:zero_count.toml}"), "batch_size=0"),
    Case("config-probability", (*T, "--config", "{file:bad_prob.toml}"), "epsilon0=1.5"),
    # --- train: run directories and resumes
    Case("run-dir-not-empty", (*T, "--run-dir", "{tmp}/held"), "is not empty", files=HELD_CONFIG_ONLY),
    Case("run-dir-holds-run", (*T, "--run-dir", "{run}"), "already holds a run"),
    Case("resume-missing", ("train", "--resume", "{tmp}/none"), "does not exist"),
    Case("resume-at-budget", ("train", "--resume", "{run}"), "already at its budget"),
    Case("resume-obs", (*R, "--obs", "pixels"), "obs='pixels'"),
    Case("resume-algo", (*R, "--algo", "noisy"), "algo='noisy'"),
    Case("resume-hidden", (*R, "--hidden", "8"), "hidden=[8]"),
    Case("resume-config", ("train", "--resume", "{run}", "--config", "{tmp}/c.toml"), "cannot be combined"),
    # --- train: fine-tuning and the shared medium
    Case("init-from-missing", (*T, "--init-from", "{tmp}/none"), "does not exist"),
    Case("init-from-other-obs", (*FT, "--obs", "pixels"), "obs 'state' there, 'pixels' here"),
    Case("init-from-other-algo", (*FT, "--algo", "noisy"), "algo 'dqn' there, 'noisy' here"),
    Case("init-from-other-hidden", (*FT, "--hidden", "8"), "[32, 32] there, [8] here"),
    Case("init-from-corrupt", (*T, "--init-from", "{file:garbage.pt}"), "corrupt"),
    Case("medium-sync-no-actors", (*T, "--medium-sync", "shared"), "needs num_actors >= 1"),
    Case("medium-sync-value", (*T, "--medium-sync", "all"), "medium_sync='all' is not allowed"),
    # --- train: services
    Case("metrics-port-in-use", ("train", "--no-progress", "--metrics-port", "{port}"), "cannot be used"),
    Case("ray-unreachable", (*T, "--num-actors", "1", "--ray-address", "127.0.0.1:{closed}"), "127.0.0.1:"),
    Case("redis-unreachable", (*T, "--redis-url", "redis://127.0.0.1:{closed}/0"), "could not be reached"),
    Case("redis-scheme", (*T, "--redis-url", "http://127.0.0.1:1/0"), "redis_url="),
    # --- eval
    Case("eval-missing", ("eval", "--checkpoint", "{tmp}/none.pt"), "does not exist"),
    *[
        Case(f"eval-{kind}", ("eval", "--checkpoint", "{file:" + kind + ".pt}"), message)
        for kind, message in (
            ("truncated", "corrupt"),
            ("garbage", "corrupt"),
            ("foreign", "never loaded"),
            ("other-shape", "hidden=[32, 32] is invalid for this learner"),
            ("other-algo", "noisy=False is invalid for this learner"),
            ("no-learner", "'learner' is missing"),
        )
    ],
    Case("eval-episodes", ("eval", "--checkpoint", "{ckpt}", "--episodes", "0"), "episodes=0"),
    Case("eval-video-suffix", (*E, "--video", "{tmp}/v.avi"), "unsupported suffix"),
    Case("eval-preset", (*E, "--env-preset", "deep-sea"), "env_preset='deep-sea'"),
    Case("eval-speed", (*E, "--refraction-speed", "-1"), "refraction_speed=-1.0"),
    Case("eval-cuda", (*E, "--device", "cuda"), "no CUDA", no_cuda=True),
    Case("eval-no-checkpoint", ("eval",), "required: --checkpoint"),
    Case("eval-abbreviation", ("eval", "--checkpoint", "{ckpt}", "--episode", "3"), "unrecognized arguments"),
    # --- bench
    Case("bench-unknown", ("bench", "nonsense"), "invalid choice"),
    Case("bench-abbreviation", ("bench", "env", "--second", "1"), "unrecognized arguments: --second"),
    Case("bench-negative", ("bench", "env", "--seconds", "-1"), "seconds=-1.0"),
    Case("bench-replay-capacity", ("bench", "replay", "--capacity", "-5"), "capacity=-5"),
    Case("bench-actors-zero", ("bench", "actors", "--num-actors", "0"), "integers >= 1"),
    # --- experiment (every row on the smoke budget: a row that wrongly starts trains briefly)
    Case("experiment-unknown", ("experiment", "fig9", "--out", "{tmp}/x"), "invalid choice"),
    Case("experiment-no-out", ("experiment", "fig4"), "required: --out"),
    Case("experiment-budget", (*X, "--budget", "huge"), "invalid choice: 'huge'"),
    Case("experiment-seeds-zero", (*X, "--seeds", "0"), "seeds=0"),
    Case("experiment-seeds-type", (*X, "--seeds", "two"), "invalid int value"),
    Case("experiment-actors-list", (*X, "--num-actors", "2,4"), "takes one count"),
    Case("experiment-actors-zero", (*X, "--num-actors", "0"), "num_actors=0"),
    Case("experiment-actors-type", (*XS, "--num-actors", "1,x"), "'1,x' is invalid"),
    Case("experiment-scaling-negative", (*XS, "--num-actors", "-1"), "num_actors=[-1]"),
    Case("experiment-algos", (*X, "--algos", "apex-ppo"), "'apex-ppo' is invalid"),
    Case("experiment-env-steps", (*X, "--env-steps", "-5"), "env_steps=-5"),
    Case("experiment-replay-ratio", (*X, "--samples-per-insert", "-1"), "samples_per_insert=-1.0"),
    Case(
        "experiment-out-file",
        ("experiment", "fig4", "--out", "{tmp}/f", "--budget", "smoke"),
        "is a file",
        files=(("f", "x"),),
    ),
    Case("experiment-ray-unreachable", (*X, "--ray-address", "127.0.0.1:{closed}"), "127.0.0.1:"),
    Case("experiment-claims-empty", ("experiment", "claims", "--out", "{tmp}"), "holds no experiment"),
    # --- plot
    Case("plot-no-runs", ("plot", "--out", "{tmp}/p.png"), "required: RUN_DIR"),
    Case("plot-no-out", ("plot", "{run}"), "required: --out"),
    Case("plot-missing-run", ("plot", "{tmp}/none", "--out", "{tmp}/p.png"), "has no episodes.csv"),
    Case("plot-suffix", ("plot", "{run}", "--out", "{tmp}/p.jpg"), "unsupported suffix"),
    Case("plot-window", ("plot", "{run}", "--out", "{tmp}/p.png", "--window", "0"), "window=0"),
    Case("plot-out-under-a-file", ("plot", "{run}", "--out", "{ckpt}/p.png"), "is a file, not a folder"),
    Case(
        "plot-out-is-folder",
        ("plot", "{run}", "--out", "{tmp}/d.png"),
        "is a folder",
        files=(("d.png/keep", ""),),
    ),
    Case(
        "plot-bad-episodes",
        ("plot", "{tmp}/r", "--out", "{tmp}/p.png"),
        "lacks the column 'actor'",
        files=(("r/config.toml", 'algo = "dqn"\n'), ("r/episodes.csv", "episode,reward\n1,abc\n")),
    ),
    Case(
        "plot-bad-number",
        ("plot", "{tmp}/r", "--out", "{tmp}/p.png"),
        "could not convert string to float",
        files=(("r/config.toml", "algo = 'dqn'\n"), ("r/episodes.csv", EPISODES + "1,0,x,9,9,0,1,1\n")),
    ),
    Case(
        "plot-bad-config",
        ("plot", "{tmp}/r", "--out", "{tmp}/p.png"),
        "config.toml",
        files=(("r/config.toml", "algo = \n"), ("r/episodes.csv", "episode,reward,length\n")),
    ),
    # --- export
    Case("export-missing", (*P, "{tmp}/none", "--format", "onnx", "--out", "{tmp}/p.onnx"), "does not exist"),
    Case("export-format", (*P, "{run}", "--format", "tflite", "--out", "{tmp}/p"), "invalid choice"),
    Case("export-no-out", (*P, "{run}", "--format", "onnx"), "required: --out"),
    Case(
        "export-out-folder-missing",
        (*P, "{run}", "--format", "onnx", "--out", "{tmp}/no/p.onnx"),
        "does not exist",
    ),
    Case(
        "export-out-exists",
        (*P, "{run}", "--format", "onnx", "--out", "{tmp}/p.onnx"),
        "already exists",
        files=(("p.onnx", "mine"),),
    ),
    Case("export-out-is-folder", (*P, "{run}", "--format", "torchscript", "--out", "{tmp}"), "is a folder"),
    *[
        Case(
            f"export-{kind}",
            (*P, "{file:" + kind + ".pt}", "--format", "torchscript", "--out", "{tmp}/p"),
            message,
        )
        for kind, message in (
            ("truncated", "corrupt"),
            ("garbage", "corrupt"),
            ("foreign", "never loaded"),
            ("no-learner", "'learner' is missing"),
        )
    ],
    # --- cluster (PATH holds no docker, or a stand-in engine: nothing is started)
    Case("cluster-no-command", ("cluster",), "required: cluster_command"),
    Case("cluster-no-docker", (*C, "--num-actors", "2"), "no Docker", docker="none"),
    Case("cluster-actors-zero", (*C, "--num-actors", "0"), "--num-actors=0", docker="none"),
    Case("cluster-workers-zero", (*C, "--workers", "0"), "--workers=0", docker="none"),
    Case("cluster-cpus", (*C, "--worker-cpus", "0"), "--worker-cpus", docker="none"),
    Case("cluster-port-range", (*C, "--grafana-port", "70000"), "GRAFANA_PORT=70000", docker="none"),
    Case("cluster-owned-flag", (*C, "--redis-url", "redis://h:1/0"), "set by the cluster", docker="none"),
    Case("cluster-train-value", (*C, "--lr", "-1"), "lr=-1.0", docker="none"),
    Case("cluster-timeout", (*C, "--timeout", "0"), "--timeout=0.0", docker="none"),
    Case(
        "cluster-no-compose-file",
        ("cluster", "up", "--project-dir", "{tmp}"),
        "has no docker-compose.yml",
        docker="fake",
    ),
    Case(
        "cluster-extra-compose-file",
        (*CF, "--compose-file", "{tmp}/none.yml"),
        "does not exist",
        docker="fake",
    ),
    Case("cluster-port-taken", (*CF, "--prometheus-port", "{port}"), "already taken", docker="fake"),
    Case(
        "cluster-publish-host",
        (*CF, "--publish-host", "no-such-host.invalid"),
        "not an address of",
        docker="fake",
    ),
    Case(
        "cluster-env-file-folder-missing",
        (*CF, "--env-file", "{tmp}/no/.env"),
        "does not exist",
        docker="fake",
    ),
    Case("cluster-env-file-is-folder", (*CF, "--env-file", "{tmp}/proj"), "is a folder", docker="fake"),
    Case("cluster-logs-tail", ("cluster", "logs", *PD, "--tail", "many"), "--tail='many'", docker="fake"),
    Case(
        "cluster-down-timeout",
        ("cluster", "down", *PD, "--stop-timeout", "-1"),
        "--stop-timeout=-1",
        docker="fake",
    ),
    # --- the program
    Case("unknown-command", ("frobnicate",), "invalid choice"),
    Case("no-command", (), "required: command"),
]
# Each costs ~3 s of CPU (a new interpreter imports torch): one in the fast run, all in CI.
SUBPROCESS_ROWS = (
    "device-cuda",
    pytest.param("eval-truncated", marks=pytest.mark.slow),
    pytest.param("metrics-port-in-use", marks=pytest.mark.slow),
)


def _snapshot(*roots: Path) -> dict[str, tuple[int, int, str]]:
    out = {}
    for root in roots:
        for p in sorted(root.rglob("*")):
            if p.is_file():
                st = p.stat()
                out[str(p)] = (st.st_size, st.st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
    return out


@contextlib.contextmanager
def _busy_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


ENGINE_OK = 'case "$1" in version) echo 27.0.0; exit 0;; compose) exit 1;; *) exit 0;; esac'


def _docker_path(case: Case, tmp: Path) -> str:
    """The PATH of a cluster row: a folder with no docker, or with stand-ins (an engine that
    answers and a compose tool that succeeds and lists no container); beside it the project."""
    (tmp / "proj").mkdir()
    (tmp / "proj" / "docker-compose.yml").write_text("services: {}\n")
    folder = tmp / "bin"
    folder.mkdir()
    if case.docker == "fake":
        for name, body in (("docker", ENGINE_OK), ("docker-compose", "exit 0")):
            (folder / name).write_text("#!/bin/sh\n" + body + "\n")
            (folder / name).chmod(0o755)
    return str(folder)


def _prepare(case: Case, tmp: Path, run: Path, port: int) -> list[str]:
    ckpt = run / "checkpoint.pt"
    for name, text in case.files:
        (tmp / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp / name).write_text(text)
    args = []
    for arg in case.args:
        if "{file:" in arg:
            name = arg.split("{file:", 1)[1].rstrip("}")
            target = tmp / name
            if name in FILES:
                FILES[name](target)
            else:
                _checkpoint_variant(name.removesuffix(".pt"))(target, ckpt)
            arg = str(target)
        args.append(
            arg.replace("{run}", str(run)).replace("{ckpt}", str(ckpt)).replace("{tmp}", str(tmp))
            .replace("{port}", str(port)).replace("{closed}", str(_closed_port()))
        )  # fmt: skip
    return args


def _check(code: int, err: str, case: Case, before: dict, after: dict) -> None:
    lines = err.strip().splitlines()
    assert code == 2, f"{case.id}: exit {code}; stderr:\n{err}"
    assert "Traceback" not in err, f"{case.id}: {err}"
    assert len(lines) == 1, f"{case.id}: {len(lines)} lines on stderr:\n{err}"
    assert case.message in lines[0], f"{case.id}: {lines[0]!r} lacks {case.message!r}"
    assert "weights_only=False" not in err and "weights_only` set to `False" not in err
    assert after == before, f"{case.id}: files changed on disk"


def test_the_table_is_large_enough():
    assert len(CASES) >= 30 and len({c.id for c in CASES}) == len(CASES)
    commands = {c.args[0] for c in CASES if c.args}
    assert {"train", "eval", "bench", "experiment", "plot", "export", "cluster"} <= commands


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_in_process(case, finished_run, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # a default runs/ folder would land here (and be seen)
    if case.no_cuda:
        monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    if case.docker:
        monkeypatch.setenv("PATH", _docker_path(case, tmp_path))
    with _busy_port() as port:
        args = _prepare(case, tmp_path, finished_run, port)
        before = _snapshot(tmp_path, finished_run)
        capsys.readouterr()
        try:
            code = main(args)
        except SystemExit as exc:  # argparse
            code = exc.code
        err = capsys.readouterr().err
        _check(code, err, case, before, _snapshot(tmp_path, finished_run))


@pytest.mark.parametrize("row", SUBPROCESS_ROWS)
def test_bad_input_as_a_process(row, finished_run, tmp_path):
    case = next(c for c in CASES if c.id == row)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    if case.no_cuda:
        env["CUDA_VISIBLE_DEVICES"] = ""
    with _busy_port() as port:
        args = _prepare(case, tmp_path, finished_run, port)
        before = _snapshot(tmp_path, finished_run)
        proc = subprocess.run(
            [sys.executable, "-m", "apex_pong.cli", *args],
            capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env,
        )  # fmt: skip
        _check(proc.returncode, proc.stderr, case, before, _snapshot(tmp_path, finished_run))


def test_ray_join_failing_after_the_checks_leaves_nothing_behind(tmp_path, monkeypatch, capsys):
    """Joining Ray fails (e.g. a wrong token) after the run directory was made: the run's files
    go again, so the same --run-dir is taken by the next try (not 'already holds a run')."""
    import apex_pong.apex.runner as runner
    import apex_pong.apex.session as session

    def refuse(*args, **kwargs):
        raise ValueError("ray_address='127.0.0.1:1' could not be joined: the token does not match")

    monkeypatch.setattr(session, "check_ray_address", lambda cfg, *a, **k: None)  # the early check
    monkeypatch.setattr(runner, "start_ray", refuse)
    run_dir = tmp_path / "nested" / "run"
    args = [*T, "--num-actors", "1", "--ray-address", "127.0.0.1:1", "--run-dir", str(run_dir)]
    for _ in range(2):
        assert main(args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].endswith("the token does not match") and "already holds" not in err[-1]
        assert not run_dir.exists() and not run_dir.parent.exists()


def test_a_resume_that_cannot_start_gets_its_config_back(finished_run, tmp_path, monkeypatch, capsys):
    import shutil

    import apex_pong.apex.runner as runner
    import apex_pong.apex.session as session

    run = tmp_path / "copy"
    shutil.copytree(finished_run, run)
    before = _snapshot(run)
    monkeypatch.setattr(session, "check_ray_address", lambda cfg, *a, **k: None)  # the early check
    monkeypatch.setattr(runner, "start_ray", lambda *a, **k: (_ for _ in ()).throw(ValueError("no join")))
    code = main(["train", "--resume", str(run), "--env-steps", "900", "--num-actors", "1",
                 "--ray-address", "127.0.0.1:1"])  # fmt: skip
    assert code == 2 and capsys.readouterr().err.strip().endswith("no join")
    after = _snapshot(run)
    assert {k: v[2] for k, v in after.items()} == {k: v[2] for k, v in before.items()}  # same bytes


def test_the_metrics_port_is_held_from_the_checks_to_the_run(tmp_path, monkeypatch):
    """The exporter is bound while the run is prepared (before anything is written) and the
    trainer takes that very exporter over: nothing can take the port in between."""
    from apex_pong.api import prepare_run

    with socket.socket() as s:  # a port that was free a moment ago
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    run = prepare_run(overrides={"run_dir": str(tmp_path / "r"), "metrics_port": port})
    try:
        with socket.socket() as other, pytest.raises(OSError):
            other.bind(("127.0.0.1", port))  # already held by this run
        assert run.metrics.port == port  # the trainer exports through this very exporter
    finally:
        run.close()
    with socket.socket() as other:
        other.bind(("127.0.0.1", port))  # released with the run
