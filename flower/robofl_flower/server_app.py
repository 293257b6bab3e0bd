"""The ServerApp: ``robofl server``'s round loop (robofl's Rust core) with Flower carrying
each round's downloads and uploads.

The loop itself — the strategy of the method, upload validation, the quorum, committing
each round to the run directory, resuming after the last committed round, the deployment —
is ``robofl.Federation.run``; this module only moves bytes through the Grid:
:class:`FlowerExchange` sends each client's download to the SuperNode that holds its slot,
sends again to a node that restarted or came back, and returns what arrived within the
round's deadline.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from logging import INFO, WARNING

from flwr.app import ConfigRecord, Context, Message, RecordDict
from flwr.common.constant import ErrorCode
from flwr.common.logger import log
from flwr.serverapp import Grid, ServerApp

import robofl

from .objects import pack, unpack
from .settings import DOWNLOAD, ROUND_INFO, UPLOAD, slot_of_name

app = ServerApp()

# Errors after which the same node may answer once it is back (it died, or lost the message).
NODE_LEVEL_ERRORS = {
    ErrorCode.NODE_UNAVAILABLE,
    ErrorCode.MESSAGE_UNAVAILABLE,
    ErrorCode.REPLY_MESSAGE_UNAVAILABLE,
    ErrorCode.CLIENT_APP_CRASHED,
}


@dataclass(frozen=True)
class Node:
    node_id: int
    # Changes when the SuperNode (re)connects: a message sent before is lost with it.
    activated_at: str


@dataclass
class Sent:
    message_id: str
    node: Node
    # A node-level error came back: send again once the node is back.
    lost: bool = False


class FlowerExchange:
    """``exchange`` for :meth:`robofl.Federation.run` over a Flower Grid."""

    def __init__(
        self,
        grid: Grid,
        method: str,
        clients: int,
        deadline: float,
        fingerprint: str,
        poll: float = 1.0,
        round_of: Callable[[bytes], int] = lambda download: robofl.describe_download(download)["round"],
    ):
        self.grid = grid
        self.fingerprint = fingerprint
        self.round_of = round_of
        self.method = method
        self.clients = clients
        self.deadline = deadline
        self.poll = poll
        # Slots nodes declared when asked (SuperNode authentication off).
        self.declared: dict[int, int] = {}

    def slots(self) -> dict[int, Node]:
        """The connected node of each slot. With SuperNode authentication a node's slot is
        its registration name (``robofl-client-K``, set by the SuperLink's operator); a node
        without such a name is asked which slot it trains."""
        nodes: dict[int, Node] = {}
        unnamed = []
        for info in self.grid.get_nodes():
            node = Node(info.node_id, info.last_activated_at)
            slot = slot_of_name(info.name) if info.name else None
            if info.name and slot is None:
                log(WARNING, "SuperNode %s is registered as '%s', which names no robofl slot", info.node_id, info.name)
                continue
            if slot is None:
                unnamed.append(node)
            elif slot < self.clients:
                nodes[slot] = node
        self.ask_slots([n.node_id for n in unnamed if n.node_id not in self.declared])
        for node in unnamed:
            slot = self.declared.get(node.node_id)
            if slot is not None and slot < self.clients and slot not in nodes:
                nodes[slot] = node
        return nodes

    def ask_slots(self, node_ids: list[int]) -> None:
        """Ask these nodes, all at once, which slot each trains."""
        if not node_ids:
            return
        queries = [Message(RecordDict(), dst_node_id=n, message_type="query") for n in node_ids]
        for reply in self.grid.send_and_receive(queries, timeout=30):
            if reply.has_error():
                continue
            slot = reply.content.config_records.get(ROUND_INFO, ConfigRecord()).get("client")
            if isinstance(slot, int):
                self.declared[reply.metadata.src_node_id] = slot

    def __call__(self, downloads: dict[int, bytes]) -> dict[int, bytes | str]:
        round_ = self.round_of(next(iter(downloads.values()))) if downloads else 0
        until = time.monotonic() + self.deadline
        uploads: dict[int, bytes] = {}
        reasons: dict[int, str] = {}
        final: set[int] = set()
        sent: dict[int, Sent] = {}
        while time.monotonic() < until:
            waiting = [k for k in downloads if k not in uploads and k not in final]
            if not waiting:
                break
            connected = self.slots()
            messages, slots = [], []
            for k in waiting:
                node = connected.get(k)
                if node is None:
                    reasons.setdefault(k, "its SuperNode is not connected")
                    continue
                previous = sent.get(k)
                if previous is None or previous.node != node or previous.lost:
                    content = pack(DOWNLOAD, downloads[k])
                    content[ROUND_INFO] = ConfigRecord(
                        {"method": self.method, "round": round_, "client": k, "fingerprint": self.fingerprint}
                    )
                    messages.append(Message(content, dst_node_id=node.node_id, message_type="train"))
                    slots.append((k, node))
            if messages:
                for (k, node), message_id in zip(slots, self.grid.push_messages(messages)):
                    if message_id:
                        if k in sent:
                            log(INFO, "round %s: sending client %s's download again (node %s)", round_, k, node.node_id)
                        sent[k] = Sent(message_id, node)
            by_id = {s.message_id: k for k, s in sent.items() if k in waiting and not s.lost}
            for reply in self.grid.pull_messages(list(by_id)) if by_id else []:
                k = by_id.get(reply.metadata.reply_to_message_id)
                if k is None:
                    continue
                if reply.has_error():
                    error = reply.error
                    reasons[k] = f"SuperNode {sent[k].node.node_id}: {error.reason} (Flower error {error.code})"
                    if error.code in NODE_LEVEL_ERRORS:
                        sent[k].lost = True
                    else:
                        final.add(k)
                    continue
                try:
                    uploads[k] = unpack(reply.content, UPLOAD)
                except ValueError as e:
                    reasons[k] = f"SuperNode {sent[k].node.node_id}: {e}"
                    final.add(k)
            time.sleep(self.poll)
        answers: dict[int, bytes | str] = dict(uploads)
        for k in downloads:
            if k not in uploads:
                why = reasons.get(k, "no reply")
                answers[k] = why if k in final else f"{why}; no upload within the {self.deadline:g} s deadline"
        return answers


@app.main()
def main(grid: Grid, context: Context) -> None:
    run_config = context.run_config
    method = str(run_config.get("method", "mosaic-fard-pcea"))
    run_dir = str(run_config.get("run-dir", ""))
    if not run_dir:
        raise ValueError("run config 'run-dir' is empty: the server needs a run directory")
    config = str(run_config.get("config", "")) or None
    deadline = float(run_config.get("deadline", 600))
    if not deadline > 0:
        raise ValueError(f"run config 'deadline' = {deadline}: a round needs a positive deadline")
    quorum = int(run_config.get("min-participants", 0))
    federation = robofl.Federation(run_dir, config=config, min_participants=quorum or None)
    exchange = FlowerExchange(grid, method, federation.clients, deadline, federation.fingerprint())
    deployment = federation.run(method, exchange, progress=lambda line: log(INFO, "%s", line))
    log(INFO, "deployment: %s", deployment)
