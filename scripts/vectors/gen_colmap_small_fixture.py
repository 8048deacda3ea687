#!/usr/bin/env python3
"""Cut the small COLMAP fixture tests/fixtures/colmap/chimney-small/ out of the real chimney model.

Input : ../shared/fixtures/chimney/map/{sparse/*.bin, database.db}, geo_origin.json (read-only)
Output: tests/fixtures/colmap/chimney-small/{sparse/cameras.bin, images.bin, points3D.bin,
        database.db, geo_origin.json}

Selection: the images named in IMAGES (a south-east arc that the `change` flight's first frames
and the `lighting` flight look at). Every keypoint of a selected image is kept (POINT2D_IDX must
keep indexing the database rows); a 3D point is kept when at least MIN_TRACK of its observations
lie in the selected images, with its track restricted to them; keypoints of dropped points get
POINT3D_ID -1. Point positions, colours and errors are copied unchanged (the error is COLMAP's
over the full track). The database gets COLMAP 3.8's schema and the cameras/images/keypoints/
descriptors rows of the selected images, byte for byte; matches stay empty.

This is an independent reader/writer (struct + sqlite3), so the Rust test that loads the result
and compares it with the full model checks both sides.

Usage: python3 scripts/vectors/gen_colmap_small_fixture.py [--shared ../shared] [--out tests/fixtures/colmap/chimney-small]
"""
import argparse
import os
import shutil
import sqlite3
import struct

IMAGES = ["map_0011.jpg", "map_0022.jpg", "map_0023.jpg", "map_0024.jpg", "map_0025.jpg", "map_0026.jpg"]
MIN_TRACK = 2
NUM_PARAMS = {0: 3, 1: 4, 2: 4, 3: 5, 4: 8, 5: 8, 6: 12, 7: 5, 8: 4, 9: 5, 10: 12}


class Reader:
    def __init__(self, data):
        self.data, self.pos = data, 0

    def take(self, fmt):
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise ValueError(f"truncated at byte {self.pos}")
        vals = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return vals

    def cstr(self):
        end = self.data.index(b"\0", self.pos)
        s = self.data[self.pos:end].decode("utf-8")
        self.pos = end + 1
        return s

    def done(self):
        if self.pos != len(self.data):
            raise ValueError(f"{len(self.data) - self.pos} trailing bytes")


def read_model(sparse):
    with open(os.path.join(sparse, "cameras.bin"), "rb") as f:
        r = Reader(f.read())
    cameras = {}
    for _ in range(r.take("Q")[0]):
        cam_id, model, w, h = r.take("IiQQ")
        cameras[cam_id] = (model, w, h, r.take("d" * NUM_PARAMS[model]))
    r.done()
    with open(os.path.join(sparse, "images.bin"), "rb") as f:
        r = Reader(f.read())
    images = {}
    for _ in range(r.take("Q")[0]):
        image_id, = r.take("I")
        qt = r.take("7d")
        cam_id, = r.take("I")
        name = r.cstr()
        n, = r.take("Q")
        pts = [r.take("ddq") for _ in range(n)]
        images[image_id] = (qt, cam_id, name, pts)
    r.done()
    with open(os.path.join(sparse, "points3D.bin"), "rb") as f:
        r = Reader(f.read())
    points = {}
    for _ in range(r.take("Q")[0]):
        pid, = r.take("Q")
        xyz = r.take("3d")
        rgb = r.take("3B")
        err, = r.take("d")
        n, = r.take("Q")
        points[pid] = (xyz, rgb, err, [r.take("II") for _ in range(n)])
    r.done()
    return cameras, images, points


def write_model(sparse, cameras, images, points):
    os.makedirs(sparse, exist_ok=True)
    with open(os.path.join(sparse, "cameras.bin"), "wb") as f:
        f.write(struct.pack("<Q", len(cameras)))
        for cid in sorted(cameras):
            model, w, h, params = cameras[cid]
            f.write(struct.pack("<IiQQ", cid, model, w, h) + struct.pack("<" + "d" * len(params), *params))
    with open(os.path.join(sparse, "images.bin"), "wb") as f:
        f.write(struct.pack("<Q", len(images)))
        for iid in sorted(images):
            qt, cid, name, pts = images[iid]
            f.write(struct.pack("<I7dI", iid, *qt, cid) + name.encode() + b"\0" + struct.pack("<Q", len(pts)))
            f.write(b"".join(struct.pack("<ddq", *p) for p in pts))
    with open(os.path.join(sparse, "points3D.bin"), "wb") as f:
        f.write(struct.pack("<Q", len(points)))
        for pid in sorted(points):
            xyz, rgb, err, track = points[pid]
            f.write(struct.pack("<Q3d3BdQ", pid, *xyz, *rgb, err, len(track)))
            f.write(b"".join(struct.pack("<II", *t) for t in track))


def main():
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=os.path.join(root, "..", "shared"))
    ap.add_argument("--out", default=os.path.join(root, "tests", "fixtures", "colmap", "chimney-small"))
    args = ap.parse_args()
    src = os.path.join(args.shared, "fixtures", "chimney")

    cameras, images, points = read_model(os.path.join(src, "map", "sparse"))
    by_name = {v[2]: k for k, v in images.items()}
    keep_images = {by_name[n] for n in IMAGES}

    small_points = {}
    for pid, (xyz, rgb, err, track) in points.items():
        t = [e for e in track if e[0] in keep_images]
        if len(t) >= MIN_TRACK:
            small_points[pid] = (xyz, rgb, err, t)
    small_images = {}
    for iid in keep_images:
        qt, cid, name, pts = images[iid]
        small_images[iid] = (qt, cid, name, [(x, y, p if p in small_points else -1) for x, y, p in pts])
    used_cams = {v[1] for v in small_images.values()}
    small_cameras = {c: cameras[c] for c in used_cams}

    os.makedirs(args.out, exist_ok=True)
    write_model(os.path.join(args.out, "sparse"), small_cameras, small_images, small_points)

    db_out = os.path.join(args.out, "database.db")
    if os.path.exists(db_out):
        os.remove(db_out)
    # immutable=1: the shared fixture is read-only; never create -wal/-shm beside it.
    src_db = sqlite3.connect("file:" + os.path.join(src, "map", "database.db") + "?immutable=1", uri=True)
    dst = sqlite3.connect(db_out)
    dst.execute("PRAGMA journal_mode=DELETE")
    for (sql,) in src_db.execute(
        "SELECT sql FROM sqlite_master WHERE sql IS NOT NULL AND name != 'sqlite_sequence' ORDER BY rowid"
    ):
        dst.execute(sql)
    ids = sorted(keep_images)
    marks = ",".join("?" * len(ids))
    for row in src_db.execute(f"SELECT * FROM cameras WHERE camera_id IN ({','.join('?' * len(used_cams))})", sorted(used_cams)):
        dst.execute(f"INSERT INTO cameras VALUES ({','.join('?' * len(row))})", row)
    for table in ["images", "keypoints", "descriptors"]:
        for row in src_db.execute(f"SELECT * FROM {table} WHERE image_id IN ({marks}) ORDER BY image_id", ids):
            dst.execute(f"INSERT INTO {table} VALUES ({','.join('?' * len(row))})", row)
    dst.commit()
    dst.execute("VACUUM")
    dst.close()
    src_db.close()
    shutil.copyfile(os.path.join(src, "geo_origin.json"), os.path.join(args.out, "geo_origin.json"))

    obs = sum(len(p[3]) for p in small_points.values())
    kps = sum(len(v[3]) for v in small_images.values())
    size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(args.out) for f in fs)
    print(f"images {len(small_images)} ({', '.join(IMAGES)}), keypoints {kps}, points {len(small_points)}, "
          f"observations {obs}, total {size} bytes")


if __name__ == "__main__":
    main()
