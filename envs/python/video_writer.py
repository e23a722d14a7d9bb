"""Writes one episode's mp4 from raw RGB frames on stdin (spawned by geopredict-eval's recorder).

    python video_writer.py --width W --height H --fps 20 --out episode.mp4

stdin carries frames back to back, each H*W*3 bytes of row-major RGB; the file is complete when
stdin closes. OpenCV's MPEG-4 Part 2 encoder (`mp4v`): in the pinned stack, needs no system
ffmpeg, and ffprobe, browsers' players and OpenCV read it.
"""

import argparse
import sys

import cv2
import numpy as np


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--width", type=int, required=True)
    ap.add_argument("--height", type=int, required=True)
    ap.add_argument("--fps", type=float, required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    size = args.width * args.height * 3
    writer = cv2.VideoWriter(args.out, cv2.VideoWriter_fourcc(*"mp4v"), args.fps, (args.width, args.height))
    if not writer.isOpened():
        sys.exit(f"error: OpenCV cannot write {args.out}")
    stdin = sys.stdin.buffer
    while True:
        buf = stdin.read(size)
        if not buf:
            break
        if len(buf) != size:
            sys.exit(f"error: truncated frame ({len(buf)} of {size} bytes)")
        frame = np.frombuffer(buf, dtype=np.uint8).reshape(args.height, args.width, 3)
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()


if __name__ == "__main__":
    main()
