"""The ClientApp: one robofl client's round per Flower message.

A SuperNode starts a fresh process for every message, so the client's learner (adapter,
optimizer, loader position) lives in its state directory: each round is restored from it,
trained once, and committed there with its upload before the reply leaves
(``robofl.Client.answer``). A round asked again — its reply lost with a crashed node, or
sent again by the ServerApp — gets the same upload without training twice, so the
federation ends where ``robofl simulate`` ends.
"""

from flwr.app import ConfigRecord, Context, Message, RecordDict
from flwr.clientapp import ClientApp

import robofl

from .objects import pack, unpack
from .settings import DOWNLOAD, ROUND_INFO, UPLOAD, NodeSettings

app = ClientApp()


@app.query()
def slot(msg: Message, context: Context) -> Message:
    """Which slot this node trains (asked when SuperNode authentication is off)."""
    settings = NodeSettings.of(context.node_config)
    return Message(RecordDict({ROUND_INFO: ConfigRecord({"client": settings.client})}), reply_to=msg)


@app.train()
def train(msg: Message, context: Context) -> Message:
    settings = NodeSettings.of(context.node_config)
    info = msg.content.config_records.get(ROUND_INFO)
    if info is None or not isinstance(info.get("method"), str):
        raise ValueError(f"the message carries no '{ROUND_INFO}' record naming the method")
    download = unpack(msg.content, DOWNLOAD)
    federation = robofl.Federation(settings.base, config=settings.config, base=settings.base)
    ours, theirs = federation.fingerprint(), info.get("fingerprint")
    if ours != theirs:
        raise ValueError(
            f"this node's federation (run config {settings.config or 'embedded default'}, base {settings.base}) "
            f"differs from the server's: fingerprint {ours[:12]}…, the server's {str(theirs)[:12]}…"
        )
    client = federation.client(str(info["method"]), settings.client)
    upload = client.answer(download, settings.state_dir)
    return Message(pack(UPLOAD, upload), reply_to=msg)
