"""FlowerExchange against a scripted Grid: which node gets which download, sending again
to a node that restarted, errors that end a client's round and errors that do not, the
deadline. (The real SuperLink and SuperNodes are in test_deployment.py.)"""

from dataclasses import dataclass, field

import pytest
from flwr.app import ConfigRecord, Error, Message, RecordDict
from flwr.common.constant import ErrorCode
from flwr.supercore.task_identity import TaskIdentity

from robofl_flower.objects import pack, unpack
from robofl_flower.server_app import FlowerExchange
from robofl_flower.settings import DOWNLOAD, ROUND_INFO, UPLOAD


@dataclass
class NodeInfo:
    node_id: int
    name: str
    last_activated_at: str = "t0"


@dataclass
class ScriptedGrid:
    """Nodes answer `train` with `upload-of-<download>` unless scripted otherwise."""

    nodes: list[NodeInfo]
    # node_id -> how it answers the n-th train message: "ok", "lose" (no reply), or an ErrorCode.
    script: dict[int, list[object]] = field(default_factory=dict)
    declared: dict[int, int] = field(default_factory=dict)
    pushed: list[tuple[int, bytes]] = field(default_factory=list)
    replies: dict[str, Message] = field(default_factory=dict)
    # Called before each pull: lets a test restart a node mid-round.
    on_pull: object = None

    def get_nodes(self):
        return list(self.nodes)

    def send_and_receive(self, messages, timeout=None):
        out = []
        for m in messages:
            node = m.metadata.dst_node_id
            slot = self.declared.get(node)
            content = RecordDict({ROUND_INFO: ConfigRecord({"client": slot})}) if slot is not None else RecordDict()
            reply = _reply(m, content)
            reply.metadata.__dict__["_src_node_id"] = node
            out.append(reply)
        self.queries = getattr(self, "queries", 0) + 1
        return out

    def push_messages(self, messages):
        ids = []
        for m in messages:
            node = m.metadata.dst_node_id
            download = unpack(m.content, DOWNLOAD)
            self.pushed.append((node, download))
            n = sum(1 for k, _ in self.pushed if k == node) - 1
            plan = self.script.get(node, [])
            action = plan[n] if n < len(plan) else "ok"
            mid = f"m{len(self.pushed)}"
            if action == "ok":
                self.replies[mid] = _reply(m, pack(UPLOAD, b"upload-of-" + download), mid)
            elif action != "lose":
                self.replies[mid] = _error_reply(m, action, mid)
            ids.append(mid)
        return ids

    def pull_messages(self, ids):
        if self.on_pull:
            self.on_pull(self)
        return [self.replies.pop(i) for i in list(ids) if i in self.replies]


def _reply(message, content, mid=None):
    reply = Message(content, reply_to=message)
    if mid:
        # The real Grid numbers a message when it is pushed; the fake numbers it here.
        reply.metadata.__dict__["_reply_to_message_id"] = mid
    return reply


def _error_reply(message, code, mid):
    return _reply(message, Error(code=int(code), reason=f"scripted {code!r}"), mid)


@pytest.fixture(autouse=True)
def task_identity():
    """Messages are made inside a Flower run; give this process one."""
    TaskIdentity.run_id, TaskIdentity.task_id, TaskIdentity.node_id = 1, 1, 1
    yield


def downloads():
    return {0: b"d0", 1: b"d1"}


def exchange(grid, deadline=5.0):
    # These downloads are not real objects: the round number is given, not read from them.
    return FlowerExchange(
        grid, "mosaic", clients=2, deadline=deadline, fingerprint="f", poll=0.01, round_of=lambda _b: 1
    )


def test_each_slot_goes_to_the_node_registered_under_its_name():
    grid = ScriptedGrid([NodeInfo(7, "robofl-client-1"), NodeInfo(3, "robofl-client-0"), NodeInfo(9, "intruder")])
    answers = exchange(grid)(downloads())
    assert answers == {0: b"upload-of-d0", 1: b"upload-of-d1"}
    assert sorted(grid.pushed) == [(3, b"d0"), (7, b"d1")]


def test_unnamed_nodes_are_asked_their_slot():
    grid = ScriptedGrid([NodeInfo(4, ""), NodeInfo(5, "")], declared={4: 1, 5: 0})
    answers = exchange(grid)(downloads())
    assert answers == {0: b"upload-of-d0", 1: b"upload-of-d1"}
    assert sorted(grid.pushed) == [(4, b"d1"), (5, b"d0")]
    # Both asked in one exchange, and not asked again.
    assert grid.queries == 1


def test_a_node_that_restarts_mid_round_gets_its_download_again():
    grid = ScriptedGrid([NodeInfo(3, "robofl-client-0"), NodeInfo(7, "robofl-client-1")], script={7: ["lose"]})
    pulls = []

    def restart_node_7(g):
        pulls.append(1)
        if len(pulls) == 3:
            g.nodes[1] = NodeInfo(7, "robofl-client-1", last_activated_at="t1")

    grid.on_pull = restart_node_7
    answers = exchange(grid)(downloads())
    assert answers == {0: b"upload-of-d0", 1: b"upload-of-d1"}
    assert [n for n, _ in grid.pushed].count(7) == 2
    assert [n for n, _ in grid.pushed].count(3) == 1


def test_node_level_errors_are_retried_and_client_app_errors_end_the_round_for_that_client():
    grid = ScriptedGrid(
        [NodeInfo(3, "robofl-client-0"), NodeInfo(7, "robofl-client-1")],
        script={3: [ErrorCode.NODE_UNAVAILABLE], 7: [ErrorCode.CLIENT_APP_RAISED_EXCEPTION]},
    )
    answers = exchange(grid)(downloads())
    assert answers[0] == b"upload-of-d0"
    assert "scripted" in answers[1] and "Flower error 2" in answers[1]
    assert [n for n, _ in grid.pushed].count(7) == 1


def test_what_has_not_arrived_by_the_deadline_is_reported_missing():
    grid = ScriptedGrid([NodeInfo(3, "robofl-client-0")], script={3: ["lose"]})
    answers = exchange(grid, deadline=0.2)(downloads())
    assert "no upload within the 0.2 s deadline" in answers[0]
    assert answers[1].startswith("its SuperNode is not connected")
