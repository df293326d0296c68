"""Writes a tiny H2O release the way the real files are written (one-line txt files of numbers per
frame: cam_pose camera-to-world, hand_pose_mano 124 values left first, obj_pose_rt class + 4x4;
cam_intrinsics.txt; rgb pngs; object meshes; the split files), with both folder spellings, a
moving head camera and a left hand missing in one sequence, a fake MANO pair, and the truth the
converter must reproduce, computed independently: numpy MANO forward of each hand (MANO_LEFT with
the shapedirs fix) moved into the first frame's camera, inv(C_start) C_t p_t, and the object mesh's
vertices through the same chain.

usage: make_h2o.py ROOT MANO_DIR TRUTH.json [LENGTH]
LENGTH (default 1) makes each row LENGTH times longer (for end-to-end runs with --windows all);
the truth covers the first window.
Samples: --frames 16 --fps 30, ids as sight names them.
"""
import json
import os
import sys

import numpy as np
from scipy.spatial.transform import Rotation

import hoi_fixture as hf

W, H = 96, 64
FX, FY, CX, CY = 80.0, 78.0, 47.0, 33.0


def line(path, values):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(" ".join("%.10g" % v for v in values) + "\n")


def main():
    root, mano_dir, truth_path = sys.argv[1:4]
    n = int(sys.argv[4]) if len(sys.argv) > 4 else 1
    right, left = hf.write_mano(mano_dir)
    rng = np.random.default_rng(9)
    meshes = {}
    for cls, name, size in ((5, "milk", [0.07, 0.07, 0.2]), (6, "cocoa", [0.08, 0.08, 0.12])):
        v, f = hf.box(size, centre=(0.0, 0.0, size[2] / 2))
        hf.write_obj(os.path.join(root, "object", name, name + ".obj"), v, f)
        meshes[cls] = v
    # (split file, id, split-file path, folder on disk, action id, class, first, last, spellings, left valid)
    rows = [
        ("train", 1, "subject1/h1/0", "subject1/h1/0", 23, 5, 0, 19, ("hand_pose_mano", "obj_pose_rt"), True),
        ("train", 2, "subject1/h2/1", "subject1/h2/1", 25, 6, 2, 21, ("hand_pose_MANO", "obj_pose_RT"), True),
        ("val", 1, "subject3/k2/0", "subject3_ego/k2/0", 5, 5, 0, 17, ("hand_pose_mano", "obj_pose_rt"), False),
    ]
    truth = {"samples": {}}
    split_dir = os.path.join(root, "label_split")
    os.makedirs(split_dir, exist_ok=True)
    files = {"train": [], "val": []}
    names = {23: "pour milk", 25: "take out cocoa", 5: "grab milk"}
    for split, rid, path, folder, action, cls, first, last, (hand_dir, obj_dir), left_valid in rows:
        last = first + (last - first + 1) * n - 1
        files[split].append("%d %s %d %d %d %d %d" % (rid, path, action, first, last, first, last + 5))
        cam4 = os.path.join(root, folder, "cam4")
        line(os.path.join(cam4, "cam_intrinsics.txt"), [FX, FY, CX, CY, W, H])
        betas = {s: rng.normal(0, 1, 10) for s in ("left", "right")}
        per_frame = {}
        c0 = None
        for t in range(first, last + 6):
            s = t / 30.0
            # The head camera turns and moves: camera-to-world.
            c = hf.rigid(Rotation.from_rotvec([0.1 * s, 0.4 * s + 0.2, -0.05]).as_matrix(), [0.3 * s, 1.2, -0.1 * s])
            line(os.path.join(cam4, "cam_pose", "%06d.txt" % t), c.ravel())
            hands = []
            truth_hands = {}
            for side, model in (("left", left), ("right", right)):
                pose = rng.normal(0, 0.3, 48)
                pose[:3] = [0.2 + s, 0.1, -0.3]
                trans = np.array([(-0.08 if side == "left" else 0.08) + 0.02 * s, 0.05, 0.42 - 0.03 * s])
                valid = 1.0 if (side == "right" or left_valid) else 0.0
                hands += [valid] + trans.tolist() + pose.tolist() + betas[side].tolist()
                wrist, joints = hf.hand_truth(model, pose, betas[side], trans)
                truth_hands[side] = (wrist, joints)
            line(os.path.join(cam4, hand_dir, "%06d.txt" % t), hands)
            o = hf.rigid(Rotation.from_euler("xyz", [0.3, -0.2 + s, 0.1]).as_matrix(), [0.0, 0.06 - 0.05 * s, 0.5])
            line(os.path.join(cam4, obj_dir, "%06d.txt" % t), [cls] + o.ravel().tolist())
            hf.write_image(os.path.join(cam4, "rgb", "%06d.png" % t), W, H, t, "PNG")
            if t == first:
                c0 = c
            m = np.linalg.inv(c0) @ c  # camera t -> first camera
            per_frame[t] = {
                "hands": {side: {"wrist": hf.apply(m, w[None])[0].tolist(), "joints": hf.apply(m, j).tolist()}
                          for side, (w, j) in truth_hands.items()},
                "parts": [hf.apply(m @ o, meshes[cls]).tolist()],
            }
        sid = "h2o-%s-%04d-%s" % (split, rid, path.replace("/", "-"))
        k = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1]])
        truth["samples"][sid] = {
            "split": "train" if split == "train" else "test",
            "task": names[action],
            "hands": ["right", "left"] if left_valid else ["right"],
            "frames": {"0": per_frame[first], "15": per_frame[first + 15]},
            "wrist_px": {side: (k @ (np.array(h["wrist"]) / h["wrist"][2]))[:2].tolist()
                         for side, h in per_frame[first]["hands"].items()},
        }
    header = "id path action_label start_act end_act start_frame end_frame\n"
    for split in ("train", "val"):
        with open(os.path.join(split_dir, "action_%s.txt" % split), "w") as f:
            f.write(header + "\n".join(files[split]) + "\n")
    with open(os.path.join(split_dir, "action_test.txt"), "w") as f:
        f.write("id path start_act end_act start_frame end_frame\n1 subject4/h1/0 0 10 0 12\n")
    json.dump(truth, open(truth_path, "w"))


if __name__ == "__main__":
    main()
