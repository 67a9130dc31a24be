"""Three relay nodes joined through a real nats-server, four real clients in one group.

The issue's must-show: everyone sees everyone across nodes; a node killed (a real process
kill) has its clients back in the group within 10 s, measured; NATS restarted, local
forwarding never stops and cross-node forwarding resumes.
"""

from __future__ import annotations

import os
import threading
import time
from contextlib import ExitStack

import pytest
from client_support import Streamer, make_uuid, pose, quick_config, running_client, wait_for
from cluster_support import RelayNode, require_nats_c
from conftest import require_c, unique_prefix

pytest.importorskip("nats", reason="nats-py: pip install 'rinions[cluster]'")

_BASE = 34000 + (os.getpid() % 100) * 30  # data ports of this test process: 3 nodes x 10


class Seen:
    """Per observing client: when each other UUID's frame last arrived, and how many."""

    def __init__(self) -> None:
        self.last: dict[str, float] = {}
        self.count: dict[str, int] = {}
        self._lock = threading.Lock()

    def observer(self, own: str):
        def observe(uuid, channel, msec, frame) -> None:
            text = uuid.decode() if isinstance(uuid, bytes) else str(uuid)
            if text != own:
                with self._lock:
                    self.last[text] = time.monotonic()
                    self.count[text] = self.count.get(text, 0) + 1

        return observe

    def fresh(self, uuid: str, within: float = 0.5) -> bool:
        return time.monotonic() - self.last.get(uuid, -1e9) < within


@pytest.mark.parametrize(("engine", "data"), [("c", "c"), ("c", "python"), ("python", "python")],
                         ids=["c-nats-c", "c-nats-py", "python"])  # fmt: skip
def test_three_nodes_four_clients_node_loss_and_nats_restart(nats_server, tmp_path, engine, data):
    """``engine``: the relays'; ``data``: what carries the datagrams between nodes (the NATS
    C client, or nats-py)."""
    if engine == "c":
        require_c("relay")
    if data == "c":
        require_nats_c()
    nodes = [RelayNode(nats_server.url, name, (_BASE + 10 * i, _BASE + 10 * i + 9), tmp_path,
                       engine=engine, cluster_engine=data)
             for i, name in enumerate("abc")]  # fmt: skip
    try:
        for node in nodes:
            node.wait_ready()
        a, b, c = (node.address for node in nodes)
        # each client starts at its own node and knows the others, in order
        homes = [(a, b, c), (a, b, c), (b, c, a), (c, a, b)]
        uuids = [make_uuid() for _ in homes]
        seen = [Seen() for _ in homes]
        with ExitStack() as stack:
            clients = []
            for i, relays in enumerate(homes):
                cfg = quick_config(relays[0][1], group="CLUSTER", uuid=uuids[i], relays=relays,
                                   keepalive=1.0, silence_timeout=None,
                                   reply_timeout=1.0)  # fmt: skip
                assert cfg.effective_silence_timeout == 3.0  # several relays: move on quickly
                observe = seen[i].observer(uuids[i])
                client, _ = stack.enter_context(
                    running_client(cfg, unique_prefix(f"cl{i}"), on_frame=observe)
                )
                clients.append(client)
            stack.enter_context(Streamer(clients, [pose(0.25)] * len(clients)))

            def everyone_sees_everyone() -> bool:
                return not missing()

            def missing() -> list[tuple[int, int]]:
                """(viewer, sender) pairs with no fresh frame."""
                return [(i, j) for i in range(4) for j in range(4)
                        if i != j and not seen[i].fresh(uuids[j])]  # fmt: skip

            assert wait_for(everyone_sees_everyone, timeout=10), missing()
            keys = {client.session.key for client in clients}
            assert len(keys) == 1, "one relay key for the group on every node"

            # -- node b killed: its client (2) comes back through node c within 10 s
            nodes[1].kill()
            killed = time.monotonic()
            assert wait_for(lambda: not seen[0].fresh(uuids[2]), timeout=5)  # it was cut off
            assert wait_for(everyone_sees_everyone, timeout=10), missing()
            back = time.monotonic() - killed
            assert back < 10.0, f"back in the group after {back:.1f} s"
            assert clients[2].session.data_addr[0] == "127.0.0.1"
            assert clients[2].stats().joins >= 2

            # -- NATS restarted: local forwarding never stops, cross-node comes back
            nats_server.stop()
            stopped = time.monotonic()
            gaps = []
            while time.monotonic() - stopped < 1.5:  # clients 0 and 1 share node a
                gaps.append(time.monotonic() - seen[0].last.get(uuids[1], 0))
                time.sleep(0.05)
            assert max(gaps) < 0.5, "local forwarding went on without NATS"
            assert wait_for(lambda: not seen[0].fresh(uuids[3]), timeout=3)  # c is cut off
            nats_server.start()
            restarted = time.monotonic()
            assert wait_for(everyone_sees_everyone, timeout=15), missing()
            print(f"node loss: back in {back:.2f} s; NATS restart: everyone again "
                  f"{time.monotonic() - restarted:.2f} s after NATS was back")  # fmt: skip
    finally:
        for node in nodes:
            node.stop()
