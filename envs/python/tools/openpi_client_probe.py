"""Talks to a policy server as openpi's own client (PyPI `openpi-client`) does, then sends it
the malformed frames a buggy client could send, and prints one JSON object of what came back.
tests/openpi_ws.rs runs it against `geopredict-eval serve`.

    .venv/openpi-client/bin/python envs/python/tools/openpi_client_probe.py HOST PORT [--once | --api-key KEY]

`--once` sends one LIBERO request and prints `{"actions_shape": ..}` or `{"error": ..}`.
`--api-key KEY` tries handshakes without, with a wrong and with the right key, and prints
the HTTP status or the chunk's shape of each.
"""

import json
import sys
import time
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


def timed(fn):
    """(fn's result, seconds it took)."""
    start = time.monotonic()
    out = fn()
    return out, round(time.monotonic() - start, 3)


def handshake_status(uri, key):
    """The HTTP status of a handshake sending `key` as openpi's client does (101 on success)."""
    headers = {"Authorization": f"Api-Key {key}"} if key is not None else None
    try:
        with websockets.sync.client.connect(uri, compression=None, max_size=None, additional_headers=headers) as ws:
            msgpack_numpy.unpackb(ws.recv())
            return 101
    except websockets.exceptions.InvalidStatus as refused:
        return refused.response.status_code


def api_key_report(host, port, key, obs):
    uri = f"ws://{host}:{port}"
    with_key = websocket_client_policy.WebsocketClientPolicy(host, port, api_key=key).infer(obs)
    return {
        "without_key": handshake_status(uri, None),
        "wrong_key": handshake_status(uri, key + "x"),
        "right_key": handshake_status(uri, key),
        "with_key_shape": list(with_key["actions"].shape),
    }


def main():
    host, port = sys.argv[1], int(sys.argv[2])
    uri = f"ws://{host}:{port}"
    obs = libero_request(np.random.default_rng(0))
    if "--api-key" in sys.argv[3:]:
        key = sys.argv[sys.argv.index("--api-key") + 1]
        print(json.dumps(api_key_report(host, port, key, obs)))
        return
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
    nan_state = dict(obs, **{"observation/state": np.array([0, 0, np.nan, 0, 0, 0, 0, 0], np.float32)})
    empty_image = dict(obs, **{"observation/image": np.zeros((0, 224, 3), np.uint8)})
    huge_image = dict(obs, **{"observation/image": np.zeros((3000, 3000, 3), np.uint8)})
    long_prompt = dict(obs, prompt="pick up the soup " * 3000)
    errors = {
        "float_image": bad_frame(uri, packer.pack(float_image)),
        "no_state": bad_frame(uri, packer.pack(no_state)),
        "truncated": bad_frame(uri, packer.pack(obs)[:1000]),
        "text_frame": bad_frame(uri, "hello"),
        "nan_state": bad_frame(uri, packer.pack(nan_state)),
        "empty_image": bad_frame(uri, packer.pack(empty_image)),
        "huge_image": bad_frame(uri, packer.pack(huge_image)),
    }
    long_prompt_reply, long_prompt_seconds = timed(lambda: bad_frame(uri, packer.pack(long_prompt)))
    errors["long_prompt"] = long_prompt_reply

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
        "long_prompt_seconds": long_prompt_seconds,
        "healthz": healthz,
    }))


if __name__ == "__main__":
    main()
