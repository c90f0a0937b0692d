#!/usr/bin/env python3
"""Screenshot a hint viewer.html in headless Chromium and assert that every person's
colour is drawn (skeleton pixels exist). Standard library only (PNG decoded by hand).

Usage: scripts/check_viewer.py OUT_DIR/viewer.html SHOT.png [persons] [frame]
(frame: open the viewer paused at that frame, through its `#frame=N` link.)
"""
import json, re, subprocess, sys, zlib

PERSON_COLOURS = ["#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4"]


def read_png(path):
    data = open(path, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    pos, idat, w, h, ctype = 8, b"", 0, 0, 0
    while pos < len(data):
        n = int.from_bytes(data[pos:pos + 4], "big")
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + n]
        if kind == b"IHDR":
            w, h = int.from_bytes(body[:4], "big"), int.from_bytes(body[4:8], "big")
            assert body[8] == 8, "8-bit PNGs only"
            ctype = body[9]
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    bpp = {2: 3, 6: 4}[ctype]
    raw = zlib.decompress(idat)
    stride = w * bpp
    rows, prev, i = [], bytearray(stride), 0
    for _ in range(h):
        f = raw[i]
        line = bytearray(raw[i + 1:i + 1 + stride])
        i += 1 + stride
        for x in range(stride):
            a = line[x - bpp] if x >= bpp else 0
            b = prev[x]
            c = prev[x - bpp] if x >= bpp else 0
            if f == 1:
                line[x] = (line[x] + a) & 255
            elif f == 2:
                line[x] = (line[x] + b) & 255
            elif f == 3:
                line[x] = (line[x] + (a + b) // 2) & 255
            elif f == 4:
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                line[x] = (line[x] + (a if pa <= pb and pa <= pc else b if pb <= pc else c)) & 255
        rows.append(bytes(line))
        prev = line
    return w, h, bpp, rows


def main():
    html, shot = sys.argv[1], sys.argv[2]
    persons = int(sys.argv[3]) if len(sys.argv) > 3 else 2
    url = "file://" + html + ("#frame=%d" % int(sys.argv[4]) if len(sys.argv) > 4 else "")
    subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--window-size=800,600",
                    "--virtual-time-budget=1500", "--screenshot=" + shot, url],
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=120)
    w, h, bpp, rows = read_png(shot)
    counts = []
    for k in range(persons):
        col = PERSON_COLOURS[k % len(PERSON_COLOURS)]
        r, g, b = (int(col[i:i + 2], 16) for i in (1, 3, 5))
        n = 0
        for row in rows:
            for x in range(0, w * bpp, bpp):
                if abs(row[x] - r) < 12 and abs(row[x + 1] - g) < 12 and abs(row[x + 2] - b) < 12:
                    n += 1
        counts.append(n)
    print(json.dumps({"screenshot": shot, "size": [w, h], "pixels_per_person": counts}))
    assert all(n >= 50 for n in counts), f"a person is missing from the screenshot: {counts}"


if __name__ == "__main__":
    main()
