"""robofl's core from Python: a client round, every server strategy step by step, the
round loop, state, PCEA conversion, accounting, and errors as RoboflError."""

import json

import pytest

import robofl
from conftest import METHOD, SMOKE, smoke_with


def tensors_of(obj: bytes) -> tuple[dict, bytes]:
    """A safetensors object's tensor entries and data, without its metadata (an upload's
    metadata holds wall-clock seconds)."""
    n = int.from_bytes(obj[:8], "little")
    header = json.loads(obj[8 : 8 + n])
    header.pop("__metadata__", None)
    return header, obj[8 + n :]


def open_server(run_dir):
    return robofl.Federation(run_dir, config=SMOKE)


def open_client_side(server_dir):
    return robofl.Federation(server_dir, config=SMOKE, base=server_dir / "base")


def one_round(federation, strategy, clients, round_):
    downloads = strategy.configure_round(round_, list(range(federation.clients)))
    uploads = [clients[k].run_round(d) for k, d in sorted(downloads.items())]
    return downloads, uploads, strategy.aggregate(round_, uploads)


@pytest.mark.parametrize("method", robofl.federated_methods())
def test_every_strategy_runs_a_round_and_resumes_from_its_saved_state(server_dir, method):
    federation = open_server(server_dir)
    clients = [federation.client(method, k) for k in range(federation.clients)]
    strategy = federation.strategy(method)
    assert strategy.name == method
    _, uploads, report = one_round(federation, strategy, clients, 1)
    assert report["accepted"] == [0, 1, 2, 3]
    assert report["rejected"] == []
    assert report["server_steps"] == 2
    saved = strategy.save_state()
    resumed = federation.strategy(method)
    resumed.restore_state(saved)
    assert resumed.configure_round(2, [0, 1, 2, 3]) == strategy.configure_round(2, [0, 1, 2, 3])


def test_the_round_loop_ends_where_the_step_by_step_strategy_ends(server_dir, tmp_path):
    # Federation.run (robofl server's loop) over an in-process exchange …
    federation = open_server(server_dir)
    clients = [federation.client(METHOD, k) for k in range(federation.clients)]
    lines = []

    def exchange(downloads):
        return {k: clients[k].run_round(d) for k, d in downloads.items()}

    deployment = federation.run(METHOD, exchange, progress=lines.append)
    assert any("round 2" in line for line in lines), lines
    # … and the same rounds driven by hand.
    by_hand = open_server(server_dir)
    hand_clients = [by_hand.client(METHOD, k) for k in range(by_hand.clients)]
    strategy = by_hand.strategy(METHOD)
    for r in (1, 2):
        one_round(by_hand, strategy, hand_clients, r)
    files = strategy.save_deployment(tmp_path / "deployment")
    assert len(files) == 5
    for f in files:
        assert (tmp_path / "deployment" / f.name).read_bytes() == (deployment / f.name).read_bytes(), f.name
    # A finished run directory resumes to its end without asking for a round.
    again = open_server(server_dir).run(METHOD, lambda d: pytest.fail("no round is left to exchange"))
    assert again == deployment


def test_a_client_answers_a_round_once_and_the_same_upload_again(server_dir, tmp_path):
    federation = open_server(server_dir)
    strategy = federation.strategy(METHOD)
    downloads = strategy.configure_round(1, [0, 1, 2, 3])
    client_side = open_client_side(server_dir)
    state = tmp_path / "client_2"
    first = client_side.client(METHOD, 2).answer(downloads[2], state)
    # A fresh process (a restarted node) asked for the same round: the committed upload.
    again = open_client_side(server_dir).client(METHOD, 2).answer(downloads[2], state)
    assert first == again
    progress = json.loads((state / "progress.json").read_text())
    assert progress == {"client": 2, "method": METHOD, "round": 1, "settled": False}
    # It matches what an in-memory client trains, and the strategy accepts it.
    assert tensors_of(federation.client(METHOD, 2).run_round(downloads[2])) == tensors_of(first)
    meta = robofl.describe_upload(first)
    assert (meta["round"], meta["client"], meta["metrics"]["steps"]) == (1, 2, 2)
    # Another slot's download is refused, as is another method's state directory.
    with pytest.raises(robofl.RoboflError, match="addressed to client 1"):
        client_side.client(METHOD, 2).answer(downloads[1], tmp_path / "elsewhere")
    with pytest.raises(robofl.RoboflError, match="belongs to client 2 of 'mosaic-fard-pcea'"):
        client_side.client("fedavg", 2).answer(downloads[2], state)


def test_uploads_are_checked_before_they_touch_the_strategy(server_dir):
    federation = open_server(server_dir)
    strategy = federation.strategy(METHOD)
    with pytest.raises(robofl.RoboflError, match="round 1 is not open"):
        strategy.aggregate(1, [])
    downloads = strategy.configure_round(1, [0, 1, 2, 3])
    clients = [federation.client(METHOD, k) for k in range(4)]
    uploads = [clients[k].run_round(downloads[k]) for k in range(4)]
    # Client 0's upload twice: the second is a replay.
    report = strategy.aggregate(1, [uploads[0], uploads[0], uploads[1]])
    assert report["accepted"] == [0, 1]
    assert report["rejected"] == [(0, "a second upload for round 1; the first one stands")]
    # An upload trained on another round's download does not belong to the open round.
    strategy.configure_round(2, [0, 1, 2, 3])
    with pytest.raises(robofl.RoboflError, match="no upload was accepted"):
        strategy.aggregate(2, [uploads[2]])
    with pytest.raises(robofl.RoboflError, match="upload 0"):
        strategy.aggregate(2, [b"not a safetensors object"])


def test_bad_input_is_a_robofl_error_naming_what_is_wrong(server_dir, tmp_path):
    with pytest.raises(robofl.RoboflError, match="'centralized' is not a federated method"):
        open_server(server_dir).strategy("centralized")
    with pytest.raises(robofl.RoboflError, match="there is no client 9"):
        open_server(server_dir).client(METHOD, 9)
    with pytest.raises(robofl.RoboflError, match="nope.toml"):
        robofl.Federation(tmp_path / "run", config=tmp_path / "nope.toml")
    with pytest.raises(robofl.RoboflError, match="min_participants"):
        robofl.Federation(tmp_path / "run", config=smoke_with(tmp_path, min_participants="9"))
    with pytest.raises(robofl.RoboflError, match="different config"):
        robofl.Federation(server_dir, config=smoke_with(tmp_path, seed="6"))
    with pytest.raises(robofl.RoboflError, match="not between 1 and the 4 clients"):
        robofl.Federation(server_dir, config=SMOKE, min_participants=5)
    with pytest.raises(robofl.RoboflError, match="download"):
        open_server(server_dir).client(METHOD, 0).run_round(b"\x00" * 12)
    with pytest.raises(robofl.RoboflError, match="rounds are numbered from 1"):
        open_server(server_dir).strategy(METHOD).configure_round(0, [0])
    with pytest.raises(robofl.RoboflError, match="saved by"):
        open_server(server_dir).strategy("fedavg").restore_state(open_server(server_dir).strategy(METHOD).save_state())
    with pytest.raises(robofl.RoboflError, match="neither 'pcea' nor 'uniform'"):
        robofl.convert_moe(tmp_path / "x.safetensors", tmp_path / "out", weights="dense")
    # A raising exchange function stops the run with its own exception.
    def broken(_downloads):
        raise KeyError("the transport broke")

    with pytest.raises(KeyError, match="the transport broke"):
        robofl.Federation(tmp_path / "fresh", config=SMOKE).run(METHOD, broken)


def test_conversion_accounting_and_artifacts(server_dir, tmp_path):
    federation = open_server(server_dir)
    clients = [federation.client(METHOD, k) for k in range(federation.clients)]
    run_dir = tmp_path / "run"
    fresh = robofl.Federation(run_dir, config=smoke_with(tmp_path, rounds="1"))
    fresh.run(METHOD, lambda downloads: {k: clients[k].run_round(d) for k, d in downloads.items()})
    moe = run_dir / METHOD / "round_001" / "server_moe.safetensors"
    files = robofl.convert_moe(moe, tmp_path / "converted", rank=2)
    assert [f.parent.name for f in files] == ["global", "client_0", "client_1", "client_2", "client_3"]
    adapter = robofl.read_adapter(files[0], base=run_dir / "base")
    # Rank 2 from rank-4 experts keeps γ = α / r = 2: α halves.
    assert adapter["kind"] == {"kind": "lora", "rank": 2, "alpha": 4.0, "dropout": 0.05}
    assert adapter["model"] == "tiny"
    uniform = robofl.convert_moe(moe, tmp_path / "uniform", weights="uniform")
    assert uniform[0].read_bytes() != files[0].read_bytes()
    with pytest.raises(robofl.RoboflError, match="rank 99: at most"):
        robofl.convert_moe(moe, tmp_path / "bad", rank=99)

    base = robofl.read_base(run_dir / "base")
    assert base["model"] == "tiny" and base["params"] > 0
    # Table 3's accounting: what a client sends each way, fp32, up plus down.
    r = federation.resources(METHOD)
    assert r == robofl.resources("tiny", METHOD, experts=4, rank=4, alpha=8.0)
    assert r["up_params"] == r["down_params"] == r["trainable_client_params"]
    assert r["mib_per_round"] == pytest.approx(2 * r["up_params"] * 4 / 2**20)
    download = federation.strategy(METHOD).configure_round(1, [0])[0]
    meta = robofl.describe_download(download)
    assert meta["params"] == r["down_params"]
    assert meta["wire_bytes"] == len(download)
    with pytest.raises(robofl.RoboflError, match="lora.rank"):
        robofl.resources("tiny", METHOD, experts=4, rank=100000)
    with pytest.raises(robofl.RoboflError, match="experts"):
        robofl.resources("tiny", METHOD, experts=10**12, rank=4)


def test_dropouts_the_quorum_and_resuming_after_a_crash(server_dir, tmp_path):
    federation = open_server(server_dir)
    clients = [federation.client(METHOD, k) for k in range(federation.clients)]

    def without_client_3(downloads):
        answers = {k: clients[k].run_round(d) for k, d in downloads.items() if k != 3}
        answers[3] = "its node went away"
        return answers

    # Four required: the round cannot close, and the error names the missing client.
    strict = robofl.Federation(tmp_path / "strict", config=SMOKE)
    with pytest.raises(robofl.RoboflError, match="3 of 4 required clients reported.*client 3: its node went away"):
        strict.run(METHOD, without_client_3)
    # Three required: both rounds close without client 3, and the round log says why.
    lenient = robofl.Federation(tmp_path / "lenient", config=SMOKE, min_participants=3)
    lenient.run(METHOD, without_client_3)
    rounds = [json.loads(line) for line in (tmp_path / "lenient" / METHOD / "rounds.jsonl").read_text().splitlines()]
    assert [r["participants"] for r in rounds] == [[0, 1, 2], [0, 1, 2]]
    assert rounds[0]["failures"] == [{"client": 3, "reason": "its node went away"}]

    # A server that dies in round 2 resumes after round 1 and ends where an unbroken run ends.
    fresh = [federation.client(METHOD, k) for k in range(federation.clients)]
    seen = []

    def dies_in_round_2(downloads):
        seen.append(robofl.describe_download(next(iter(downloads.values())))["round"])
        if seen[-1] == 2:
            raise RuntimeError("the server host lost power")
        return {k: fresh[k].run_round(d) for k, d in downloads.items()}

    crashed = tmp_path / "crashed"
    with pytest.raises(RuntimeError, match="lost power"):
        robofl.Federation(crashed, config=SMOKE).run(METHOD, dies_in_round_2)
    # The clients kept their own state (as remote clients do); the server resumes round 2.
    resumed = robofl.Federation(crashed, config=SMOKE).run(
        METHOD, lambda downloads: {k: fresh[k].run_round(d) for k, d in downloads.items()}
    )
    unbroken = [federation.client(METHOD, k) for k in range(federation.clients)]
    reference = robofl.Federation(tmp_path / "unbroken", config=SMOKE).run(
        METHOD, lambda downloads: {k: unbroken[k].run_round(d) for k, d in downloads.items()}
    )
    for name in ("server.safetensors", "client_0.safetensors", "client_3.safetensors"):
        assert (resumed / name).read_bytes() == (reference / name).read_bytes(), name


def test_server_and_clients_compare_fingerprints(server_dir, tmp_path):
    server = open_server(server_dir)
    assert open_client_side(server_dir).fingerprint() == server.fingerprint()
    other_seed = smoke_with(tmp_path, seed="6")
    elsewhere = robofl.Federation(server_dir, config=other_seed, base=server_dir / "base")
    assert elsewhere.fingerprint() != server.fingerprint()


def test_rust_work_releases_the_gil(server_dir):
    """Flower's heartbeat threads must keep running while a round trains or aggregates."""
    import threading
    import time

    federation = open_server(server_dir)
    strategy = federation.strategy(METHOD)
    downloads = strategy.configure_round(1, [0, 1, 2, 3])
    clients = [federation.client(METHOD, k) for k in range(4)]
    uploads = [clients[k].run_round(downloads[k]) for k in range(3)]
    ticks, stop = [], threading.Event()

    def tick():
        while not stop.is_set():
            ticks.append(time.monotonic())
            time.sleep(0.001)

    thread = threading.Thread(target=tick)
    thread.start()
    try:
        time.sleep(0.2)  # the thread's own pace on this machine, now
        calibration = len(ticks) / 0.2
        calls = []
        for work in (lambda: clients[3].run_round(downloads[3]), lambda: strategy.aggregate(1, uploads)):
            start = time.monotonic()
            work()
            calls.append((start, time.monotonic()))
    finally:
        stop.set()
        thread.join()
    for start, end in calls:
        during = sum(1 for t in ticks if start < t < end)
        # Holding the GIL, the thread could tick only in an instant before the call began.
        assert during > 0.25 * calibration * (end - start), (during, calibration, end - start)
