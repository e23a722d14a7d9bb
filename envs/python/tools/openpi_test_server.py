"""A policy server speaking openpi's websocket protocol with openpi's own wire code
(`openpi_client.msgpack_numpy`, the `websockets` package, as openpi's
`websocket_policy_server.py`): it logs every request's keys, shapes and dtypes as a JSON line
and answers a zero action chunk. tests/openpi_ws.rs points `--policy ws://..` at it.

    .venv/openpi-client/bin/python envs/python/tools/openpi_test_server.py --log FILE \
        [--port P] [--api-key KEY] [--fail-after N] [--drop-at N] [--nan-after N] [--dump DIR] [--horizon 50] [--action-dim 7]

Prints `listening on PORT` once it accepts connections. `--fail-after N` answers the
(N+1)-th request and later ones as openpi's server answers an exception: the traceback as a
text frame, then close code 1011. `--dump DIR` writes the first request's images as raw bytes,
`DIR/observation_image.rgb` and `DIR/observation_wrist_image.rgb`. `--drop-at N` drops the TCP
connection instead of answering the N-th request (once), as a crashed proxy or server would.
`--nan-after N` answers the (N+1)-th request and later ones with a chunk holding a NaN, as a
diverged model would.
"""

import argparse
import http
import json
import os

import numpy as np
import websockets.frames
import websockets.sync.server
from openpi_client import msgpack_numpy


def describe(value):
    if isinstance(value, np.ndarray):
        return {"shape": list(value.shape), "dtype": str(value.dtype)}
    if isinstance(value, np.generic):
        return {"scalar": str(value.dtype), "value": value.item()}
    return {"value": value}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--log", required=True)
    ap.add_argument("--api-key")
    ap.add_argument("--fail-after", type=int)
    ap.add_argument("--dump")
    ap.add_argument("--drop-at", type=int)
    ap.add_argument("--nan-after", type=int)
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--action-dim", type=int, default=7)
    args = ap.parse_args()
    served = [0]
    log = open(args.log, "a", buffering=1)

    def check_key(connection, request):
        if args.api_key and request.headers.get("Authorization") != f"Api-Key {args.api_key}":
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "Unauthorized\n")
        return None

    def handler(ws):
        packer = msgpack_numpy.Packer()
        ws.send(packer.pack({"server": "openpi_test_server"}))
        for message in ws:
            obs = msgpack_numpy.unpackb(message)
            log.write(json.dumps({k: describe(v) for k, v in obs.items()}) + "\n")
            if args.dump and served[0] == 0:
                for key in ["observation/image", "observation/wrist_image"]:
                    np.ascontiguousarray(obs[key]).tofile(os.path.join(args.dump, key.replace("/", "_") + ".rgb"))
            served[0] += 1
            if served[0] == args.drop_at:
                ws.socket.close()  # no answer, no close frame
                return
            if args.fail_after is not None and served[0] > args.fail_after:
                ws.send("Traceback (most recent call last):\nRuntimeError: test server told to fail")
                ws.close(websockets.frames.CloseCode.INTERNAL_ERROR, "Internal server error. Traceback included in previous frame.")
                return
            actions = np.zeros((args.horizon, args.action_dim), dtype=np.float32)
            if args.nan_after is not None and served[0] > args.nan_after:
                actions[3, 2] = np.nan
            ws.send(packer.pack({"actions": actions, "server_timing": {"infer_ms": 0.0}}))

    with websockets.sync.server.serve(handler, "127.0.0.1", args.port, compression=None, max_size=None,
                                      process_request=check_key) as server:
        print(f"listening on {server.socket.getsockname()[1]}", flush=True)
        server.serve_forever()


if __name__ == "__main__":
    main()
