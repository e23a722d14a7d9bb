"""Decodes a video and prints {"frames": N, "width": W, "height": H} (frames counted by decoding
every one, not from the container's header). Used by the recording tests.

    python probe_video.py episode.mp4
"""

import json
import sys

import cv2


def main():
    cap = cv2.VideoCapture(sys.argv[1])
    if not cap.isOpened():
        sys.exit(f"error: cannot open {sys.argv[1]}")
    frames, size = 0, (0, 0)
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames += 1
        size = (frame.shape[1], frame.shape[0])
    print(json.dumps({"frames": frames, "width": size[0], "height": size[1], "fps": cap.get(cv2.CAP_PROP_FPS)}))


if __name__ == "__main__":
    main()
