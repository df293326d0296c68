"""Writes a tiny HOI4D release the way the real files are written (hand pickles with numpy arrays,
object pose JSON in both forms and as a Python literal, intrin.npy, action JSON, align_rgb jpgs,
rigid and articulated CAD models with mobility_v2.json), a fake MANO pair, and the truth the
converter must reproduce, computed independently: the numpy MANO forward pass (wrist = J0 + trans,
21 joints) and scipy's Euler 'XYZ' for the part poses, as camera-frame mesh vertices.

usage: make_hoi4d.py ROOT MANO_DIR TRUTH.json [LENGTH]
LENGTH (default 1) multiplies the sequences' lengths (for end-to-end runs that need more
samples); the truth covers the first window of each stretch.
Samples: --frames 16 --fps 15 (the fixture's rate), ids as sight names them.
"""
import json
import os
import pickle
import sys

import numpy as np
from scipy.spatial.transform import Rotation

import hoi_fixture as hf

W, H = 96, 64
K = np.array([[80.0, 0, 48.0], [0, 80.0, 32.0], [0, 0, 1]])
FPS = 15.0


def write_pickle(path, d, protocol, old_numpy):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    b = pickle.dumps(d, protocol=protocol)
    if old_numpy:
        # numpy < 2 writes the module path numpy.core; protocols 2-3 name it as text (GLOBAL).
        b = b.replace(b"numpy._core", b"numpy.core")
    with open(path, "wb") as f:
        f.write(b)


def pose_json(entries, key):
    return {key: entries}


def entry(label, t, rot, dims, i):
    e = Rotation.from_matrix(rot).as_euler("XYZ")
    return {
        "id": str(i),
        "label": label,
        "center": {"x": t[0], "y": t[1], "z": t[2]},
        "rotation": {"x": e[0], "y": e[1], "z": e[2]},
        "dimensions": {"length": dims[0], "width": dims[1], "height": dims[2]},
    }


def python_literal(obj):
    """The object as a Python literal (single quotes, True/False/None), like the files the official
    loader evals."""
    return repr(obj)


def main():
    root, mano_dir, truth_path = sys.argv[1:4]
    n = int(sys.argv[4]) if len(sys.argv) > 4 else 1
    right, _ = hf.write_mano(mano_dir)
    rng = np.random.default_rng(5)
    truth = {"samples": {}}
    seqs = []
    # (seq, category folder, label(s), instance, number of video frames, annotated frames)
    kettle1 = "ZY20210800001/H1/C12/N01/S10/s01/T2"
    kettle2 = "ZY20210800001/H1/C12/N02/S11/s01/T2"
    laptop = "ZY20210800002/H2/C3/N03/S20/s02/T2"
    other = "ZY20210800002/H2/C1/N04/S20/s02/T1"  # ToyCar: not one of the paper's groups
    plan = [
        (kettle1, list(range(0, 20)) + list(range(22, 40 * n)), 40 * n, "padded0"),
        (kettle2, list(range(0, 20 * n)), 20 * n, "plain"),
        (laptop, list(range(0, 20 * n)), 20 * n, "padded"),
    ]
    os.makedirs(root, exist_ok=True)
    with open(os.path.join(root, "release.txt"), "w") as f:
        for s in (kettle1, kettle2, laptop, other):
            f.write(s + "\n")
    for cam in ("ZY20210800001", "ZY20210800002"):
        d = os.path.join(root, "camera_params", cam)
        os.makedirs(d, exist_ok=True)
        np.save(os.path.join(d, "intrin.npy"), K)
    cad = os.path.join(root, "HOI4D_CAD_Model_for_release")
    kettle_mesh = {}
    for inst in (1, 2):
        v, f = hf.box([0.12, 0.1, 0.16 + 0.01 * inst])
        hf.write_obj(os.path.join(cad, "rigid/Kettle/%03d.obj" % inst), v, f)
        kettle_mesh[inst] = (v, [0.12, 0.1, 0.16 + 0.01 * inst])
    # Laptop: new-0 = display, new-1 = keyboard (so the label pairing must look at the sizes).
    kb_v, kb_f = hf.box([0.30, 0.02, 0.20])
    dp_v, dp_f = hf.box([0.30, 0.20, 0.01], centre=(0.0, 0.11, -0.105))
    hinge_o, hinge_d = np.array([0.0, 0.01, -0.1]), np.array([1.0, 0.0, 0.0])
    a_m = hf.rigid(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [0.0, -0.11, 0.1])
    a_b = hf.rigid(Rotation.from_euler("y", 30, degrees=True).as_matrix(), [0.01, 0.0, 0.02])
    art = os.path.join(cad, "articulated/Laptop/003")
    hf.write_obj(os.path.join(art, "objs/new-0.obj"), dp_v, dp_f)
    hf.write_obj(os.path.join(art, "objs/new-0-align.obj"), hf.apply(a_m, dp_v), dp_f)
    hf.write_obj(os.path.join(art, "objs/new-1.obj"), kb_v, kb_f)
    hf.write_obj(os.path.join(art, "objs/new-1-align.obj"), hf.apply(a_b, kb_v), kb_f)
    json.dump([{"id": 0, "parent": -1, "joint": "hinge", "name": "screen_hinge", "parts": [{"id": 0}],
                "jointData": {"axis": {"origin": hinge_o.tolist(), "direction": hinge_d.tolist()},
                              "limit": {"a": 0, "b": 120, "noLimit": False}}}],
              open(os.path.join(art, "mobility_v2.json"), "w"))
    json.dump({"text": "Laptop", "children": [{"name": "screen", "objs": ["new-0"]}, {"name": "base", "objs": ["new-1"]}]},
              open(os.path.join(art, "result.json"), "w"))

    pick = 0
    for seq, frames, nvid, naming in plan:
        is_laptop = seq == laptop
        inst = int(seq.split("/")[3][1:])
        rel_dir = seq
        for t in range(nvid):
            hf.write_image(os.path.join(root, "HOI4D_release", rel_dir, "align_rgb/%05d.jpg" % t), W, H, t, "JPEG")
        ann = os.path.join(root, "HOI4D_annotations", rel_dir)
        os.makedirs(os.path.join(ann, "action"), exist_ok=True)
        if is_laptop:
            act = {"info": {"Duration": nvid / FPS}, "markResult": {"marks": []}, "workload": 1}
        else:
            act = {"info": {"duration": nvid / FPS}, "events": [{"id": 0, "event": "Pickup", "startTime": 0.0, "endTime": 1.0}]}
        json.dump(act, open(os.path.join(ann, "action/color.json"), "w"))
        betas = rng.normal(0, 1, 10)
        per_frame = {}
        for i, t in enumerate(frames):
            s = t / 40.0
            pose = rng.normal(0, 0.3, 48)
            pose[:3] = [0.3 + s, -0.2, 0.1 + s]
            trans = np.array([0.02 + 0.05 * s, -0.01, 0.45 + 0.02 * s])
            d = {"poseCoeff": pose.astype(np.float32 if pick % 2 else np.float64),
                 "beta": betas.astype(np.float32 if pick % 2 else np.float64),
                 "trans": trans.astype(np.float32 if pick % 2 else np.float64),
                 "kps2D": rng.random((21, 2)) * 90}
            proto = [2, 3, 4, 5][pick % 4]
            write_pickle(os.path.join(root, "handpose/refinehandpose_right", rel_dir, "%d.pickle" % t), d, proto,
                         old_numpy=proto <= 3 and pick % 3 == 0)
            pick += 1
            # What the converter reads back (float32 rounding included).
            p_r = d["poseCoeff"].astype(np.float64)
            wrist, joints = hf.hand_truth(right, p_r, d["beta"].astype(np.float64), d["trans"].astype(np.float64))
            obj_rot = Rotation.from_euler("XYZ", [0.2 + s, -0.4 + 0.5 * s, 0.3]).as_matrix()
            obj_t = np.array([0.05 - 0.1 * s, 0.03, 0.5 + 0.03 * s])
            w = hf.rigid(obj_rot, obj_t)
            entries = []
            verts = []
            if is_laptop:
                theta = 0.3 + 1.2 * s
                hrot = Rotation.from_rotvec(hinge_d * theta).as_matrix()
                hmat = hf.rigid(hrot, hinge_o - hrot @ hinge_o)
                t_b = w @ np.linalg.inv(a_b)
                t_m = w @ hmat @ np.linalg.inv(a_m)
                entries.append(entry("Laptopdisplay", t_m[:3, 3], t_m[:3, :3], [0.30, 0.20, 0.01], 0))
                entries.append(entry("Laptopkeyboard", t_b[:3, 3], t_b[:3, :3], [0.30, 0.02, 0.20], 1))
                # Camera-frame vertices: base from its align mesh, the display from its align mesh.
                verts = [hf.apply(t_b, hf.apply(a_b, kb_v)).tolist(), hf.apply(t_m, hf.apply(a_m, dp_v)).tolist()]
            else:
                v, dims = kettle_mesh[inst]
                entries.append(entry("kettle", obj_t, obj_rot, dims, 0))
                verts = [hf.apply(w, v).tolist()]
            key = "objects" if (is_laptop and i % 2) else "dataList"
            name = ("%05d.json" % t) if naming.startswith("padded") else ("%d.json" % t)
            path = os.path.join(ann, "objpose", name)
            os.makedirs(os.path.dirname(path), exist_ok=True)
            with open(path, "w") as fh:
                if seq == kettle2 and i == 3:
                    fh.write(python_literal({"dataList": json.loads(json.dumps(entries)), "ok": True}))
                else:
                    json.dump(pose_json(entries, key), fh)
            if is_laptop and t == 0:
                truth["hinge_cam"] = {"axis": (obj_rot @ hinge_d).tolist(), "point": hf.apply(w, hinge_o[None])[0].tolist(),
                                      "angles": [0.3, 0.3 + 1.2 * 15 / 40.0]}
            per_frame[t] = {"wrist": wrist.tolist(), "joints": joints.tolist(), "parts": verts,
                            "theta": theta if is_laptop else None}
        # Samples: one window of 16 frames per stretch (the gap at 20-21 splits kettle1).
        stretches = [[f for f in frames if f < 20]] + ([[f for f in frames if f >= 22]] if seq == kettle1 else [])
        for st in stretches:
            start = st[0]
            sid = "hoi4d-%s-f%05d" % (seq.replace("/", "-"), start)
            truth["samples"][sid] = {
                "split": "test" if inst == 2 else "train",
                "task": "open/close laptop" if is_laptop else "pour kettle",
                "frames": {"0": per_frame[start], "15": per_frame[start + 15]},
                "wrist_px": (K @ (np.array(per_frame[start]["wrist"]) / per_frame[start]["wrist"][2]))[:2].tolist(),
            }
    truth["hinge"] = {"axis": hinge_d.tolist(), "origin": hinge_o.tolist()}
    json.dump(truth, open(truth_path, "w"))


if __name__ == "__main__":
    main()
