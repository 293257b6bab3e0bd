"""A real Flower deployment on 127.0.0.1: one SuperLink with TLS and SuperNode
authentication, four authenticated SuperNodes, the app started with `flwr run`, two rounds
of mosaic-fard-pcea on the built-in suite. SuperNode 3 is killed (SIGKILL) while its round-1
message is in flight and started again: the round completes, and the deployed adapters are
byte for byte those of `robofl simulate` with the same config and seed."""

import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec

REPO = pathlib.Path(__file__).resolve().parents[2]
APP = REPO / "flower"
SMOKE = REPO / "configs" / "simulate" / "smoke.toml"
METHOD = "mosaic-fard-pcea"
ROBOFL = pathlib.Path(os.environ.get("ROBOFL_BIN", REPO / "target" / "debug" / "robofl"))
BIN = pathlib.Path(sys.executable).parent
# Every wait of this test is bounded; the whole test stays well inside this.
LIMIT = 420.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Process:
    """A process in its own session, its output in a log file; killed with its children."""

    def __init__(self, name: str, args: list, env: dict, logs: pathlib.Path):
        self.name, self.args, self.env = name, [str(a) for a in args], env
        self.log_file = logs / f"{name}.log"
        self.start()

    def start(self):
        self.log = open(self.log_file, "ab")
        self.proc = subprocess.Popen(
            self.args, stdout=self.log, stderr=subprocess.STDOUT, env=self.env, start_new_session=True
        )

    def text(self) -> str:
        return self.log_file.read_text(errors="replace")

    def wait_for(self, needle: str, timeout: float, after: int = 0) -> None:
        until = time.monotonic() + timeout
        while time.monotonic() < until:
            if needle in self.text()[after:]:
                return
            if self.proc.poll() is not None:
                pytest.fail(f"{self.name} exited ({self.proc.returncode}) before '{needle}':\n{self.text()[-3000:]}")
            time.sleep(0.2)
        pytest.fail(f"{self.name}: no '{needle}' within {timeout:.0f} s:\n{self.text()[-3000:]}")

    def kill(self, sig=signal.SIGKILL):
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass
            self.proc.wait(timeout=30)
        self.log.close()


def supernode_key(path: pathlib.Path) -> pathlib.Path:
    """An ECDSA P-384 key pair in OpenSSH format (what `ssh-keygen -t ecdsa -b 384` makes)."""
    key = ec.generate_private_key(ec.SECP384R1())
    path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.OpenSSH, serialization.NoEncryption()
        )
    )
    public = path.with_suffix(".pub")
    public.write_bytes(key.public_key().public_bytes(serialization.Encoding.OpenSSH, serialization.PublicFormat.OpenSSH))
    return public


def run(args, env=None, timeout=300):
    done = subprocess.run([str(a) for a in args], env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"{args[0]} failed:\n{done.stdout}\n{done.stderr}"
    return done.stdout


@pytest.fixture
def processes():
    started: list[Process] = []
    yield started
    for p in reversed(started):
        p.kill()


def test_a_flower_deployment_survives_a_killed_supernode_and_ends_where_simulate_ends(tmp_path, processes):
    assert ROBOFL.exists(), f"{ROBOFL} is missing: build it first (cargo build -p robofl-cli) or set ROBOFL_BIN"
    started = time.monotonic()
    run([ROBOFL, "simulate", "--config", SMOKE, "--out", tmp_path / "sim"])
    certs = tmp_path / "certs"
    run([ROBOFL, "certs", "--clients", "1", "--out", certs])
    logs = tmp_path / "logs"
    logs.mkdir()

    def env_for(name: str) -> dict:
        home = tmp_path / "flwr" / name
        home.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, FLWR_HOME=str(home), FLWR_TELEMETRY_ENABLED="0", FLWR_DISABLE_UPDATE_CHECK="1")
        env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
        return env

    # Fleet, Control and Runtime APIs share the SuperLink's one port.
    port = free_port()
    superlink = Process(
        "superlink",
        [BIN / "flower-superlink", "--ssl-ca-certfile", certs / "ca.crt", "--ssl-certfile", certs / "server.crt",
         "--ssl-keyfile", certs / "server.key", "--enable-supernode-auth", "--database", tmp_path / "superlink.db",
         "--disable-runtime-dependency-installation", "--host", "127.0.0.1", "--port", port],
        env_for("superlink"),
        logs,
    )
    processes.append(superlink)
    cli_env = env_for("cli")
    (pathlib.Path(cli_env["FLWR_HOME"]) / "config.toml").write_text(
        f'[superlink]\ndefault = "robofl"\n\n[superlink.robofl]\naddress = "127.0.0.1:{port}"\n'
        f'root-certificates = "{certs / "ca.crt"}"\n'
    )
    superlink.wait_for("Starting Flower SuperLink", 60)

    run_dir = tmp_path / "server"
    base = run_dir / "base"
    nodes = []
    for k in range(4):
        public = supernode_key(tmp_path / f"node_{k}")
        until = time.monotonic() + 60
        while True:  # the Control API may still be starting
            done = subprocess.run(
                [str(BIN / "flwr"), "supernode", "register", str(public), "robofl", "--name", f"robofl-client-{k}"],
                env=cli_env, capture_output=True, text=True, timeout=60,
            )
            if done.returncode == 0:
                break
            assert time.monotonic() < until, f"registering node {k}:\n{done.stdout}\n{done.stderr}"
            time.sleep(1)
        node_config = (
            f'robofl-client={k} robofl-base="{base}" robofl-state-dir="{tmp_path / "nodes" / str(k)}" '
            f'robofl-config="{SMOKE}"'
        )
        node = Process(
            f"supernode_{k}",
            [BIN / "flower-supernode", "--superlink", f"127.0.0.1:{port}", "--root-certificates", certs / "ca.crt",
             "--auth-supernode-private-key", tmp_path / f"node_{k}", "--node-config", node_config,
             "--port", free_port()],
            env_for(f"node_{k}"),
            logs,
        )
        processes.append(node)
        nodes.append(node)

    flwr_run = Process(
        "flwr_run",
        [BIN / "flwr", "run", APP, "robofl", "--stream", "--run-config",
         f'run-dir="{run_dir}" config="{SMOKE}" deadline=300 method="{METHOD}"'],
        cli_env,
        logs,
    )
    processes.append(flwr_run)

    # SuperNode 3 dies while its round-1 message is in flight, and comes back.
    nodes[3].wait_for("Start `flwr-clientapp` process", LIMIT - (time.monotonic() - started))
    nodes[3].kill()
    restart_until = time.monotonic() + 180
    while True:
        mark = len(nodes[3].text())
        nodes[3].start()
        time.sleep(8)
        if nodes[3].proc.poll() is None:
            break
        # A node back within about a minute of a crash is refused; try again.
        assert time.monotonic() < restart_until, f"SuperNode 3 could not rejoin:\n{nodes[3].text()[mark:]}"
        time.sleep(5)

    remaining = LIMIT - (time.monotonic() - started)
    until = time.monotonic() + remaining
    deployment = run_dir / METHOD / "deployment"
    while not (deployment / "client_3.safetensors").exists() or flwr_run.proc.poll() is None:
        assert time.monotonic() < until, (
            f"the run did not finish:\n{flwr_run.text()[-4000:]}\n{superlink.text()[-2000:]}"
        )
        time.sleep(1)

    rounds = (run_dir / METHOD / "rounds.jsonl").read_text().splitlines()
    assert len(rounds) == 2, rounds
    assert "sending client 3's download again" in flwr_run.text() + superlink.text()
    sim = tmp_path / "sim" / METHOD / "deployment"
    names = sorted(p.name for p in sim.glob("*.safetensors"))
    assert names == ["client_0.safetensors", "client_1.safetensors", "client_2.safetensors",
                     "client_3.safetensors", "server.safetensors"]
    for name in names:
        assert (deployment / name).read_bytes() == (sim / name).read_bytes(), name
