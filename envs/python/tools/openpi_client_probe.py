"""Talks to a policy server as openpi's own client (PyPI `openpi-client`) does, then sends it
the malformed frames a buggy client could send, and prints one JSON object of what came back.
tests/openpi_ws.rs runs it against `geopredict-eval serve`.

    .venv/openpi-client/bin/python envs/python/tools/openpi_client_probe.py HOST PORT [--once]

`--once` sends one LIBERO request and prints `{"actions_shape": ..}` or `{"error": ..}`.
"""

import json
import sys
import urllib.request

import numpy as np
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client import websocket_client_policy


def libero_request(rng):
    """The observation openpi's LIBERO client sends (examples/libero/main.py): two 224x224
    uint8 images, the 8-dim state, the prompt."""
    return {
        "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(8).astype(np.float32),
        "prompt": "pick up the alphabet soup and place it in the basket",
    }


def bad_frame(uri, payload):
    """Sends one frame on a new connection; returns (text the server answered, close code)."""
    with websockets.sync.client.connect(uri, compression=None, max_size=None) as ws:
        msgpack_numpy.unpackb(ws.recv())  # metadata
        ws.send(payload)
        reply = ws.recv()
        try:
            ws.recv()
        except websockets.exceptions.ConnectionClosed as closed:
            code = closed.rcvd.code if closed.rcvd else None
        else:
            code = None
        return (reply if isinstance(reply, str) else "<binary reply>"), code


def main():
    host, port = sys.argv[1], int(sys.argv[2])
    uri = f"ws://{host}:{port}"
    obs = libero_request(np.random.default_rng(0))
    client = websocket_client_policy.WebsocketClientPolicy(host, port)
    if "--once" in sys.argv[3:]:
        try:
            print(json.dumps({"actions_shape": list(client.infer(obs)["actions"].shape)}))
        except RuntimeError as e:
            print(json.dumps({"error": str(e)}))
        return
    first = client.infer(obs)
    second = client.infer(obs)  # same connection: the server's next noise seed

    packer = msgpack_numpy.Packer()
    float_image = dict(obs, **{"observation/image": obs["observation/image"].astype(np.float32) / 255})
    no_state = {k: v for k, v in obs.items() if k != "observation/state"}
    errors = {
        "float_image": bad_frame(uri, packer.pack(float_image)),
        "no_state": bad_frame(uri, packer.pack(no_state)),
        "truncated": bad_frame(uri, packer.pack(obs)[:1000]),
        "text_frame": bad_frame(uri, "hello"),
    }

    again = websocket_client_policy.WebsocketClientPolicy(host, port).infer(obs)
    with urllib.request.urlopen(f"http://{host}:{port}/healthz", timeout=10) as r:
        healthz = [r.status, r.read().decode()]
    print(json.dumps({
        "metadata": client.get_server_metadata(),
        "actions_shape": list(first["actions"].shape),
        "actions_dtype": str(first["actions"].dtype),
        "actions_finite": bool(np.isfinite(first["actions"]).all()),
        "server_timing": sorted(first["server_timing"]),
        "second_server_timing": sorted(second["server_timing"]),
        "second_request_differs": bool(not np.array_equal(first["actions"], second["actions"])),
        "new_connection_repeats_first": bool(np.array_equal(first["actions"], again["actions"])),
        "errors": errors,
        "healthz": healthz,
    }))


if __name__ == "__main__":
    main()
