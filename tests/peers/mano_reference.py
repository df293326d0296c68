"""Independent MANO reference for sight's tests: writes a random MANO-format pickle with the real
Python pickler (numpy arrays, a scipy.sparse CSC J_regressor) and computes the posed mesh with a
plain numpy implementation of MANO's forward pass (as smplx's lbs), so the Rust loader and layer can
be checked against both the real file format and an implementation that shares no code with them.

usage: mano_reference.py OUT.pkl PROTOCOL POSE.json EXPECTED.json
"""
import json
import pickle
import sys

import numpy as np
import scipy.sparse

PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]
TIPS = [745, 317, 444, 556, 673]
OPENPOSE = [0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20]


def random_model(seed):
    r = np.random.default_rng(seed)
    v = 778
    jr = np.zeros((16, v))
    for j in range(16):
        idx = r.choice(v, 8, replace=False)
        w = r.random(8) + 0.1
        jr[j, idx] = w / w.sum()
    weights = r.random((v, 16)) ** 4
    weights /= weights.sum(1, keepdims=True)
    kt = np.array([[4294967295] + PARENTS[1:], list(range(16))], dtype=np.int64)
    return {
        "v_template": (r.random((v, 3)) - 0.5) * 0.1,
        "shapedirs": (r.random((v, 3, 10)) - 0.5) * 2e-3,
        "posedirs": (r.random((v, 3, 135)) - 0.5) * 2e-3,
        "J_regressor": scipy.sparse.csc_matrix(jr),
        "weights": weights,
        "kintree_table": kt,
        "f": r.integers(0, v, (1538, 3)).astype(np.uint32),
        "hands_mean": (r.random(45) - 0.5) * 0.4,
        "hands_components": r.random((45, 45)),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


def rodrigues(aa):
    theta = np.linalg.norm(aa)
    if theta < 1e-12:
        return np.eye(3)
    k = aa / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


def forward(m, pose, betas, trans):
    jr = m["J_regressor"].toarray()
    v_shaped = m["v_template"] + m["shapedirs"] @ betas
    joints = jr @ v_shaped
    rots = [rodrigues(pose[3 * i: 3 * i + 3]) for i in range(16)]
    feat = np.concatenate([(rots[i] - np.eye(3)).ravel() for i in range(1, 16)])
    v_posed = v_shaped + m["posedirs"] @ feat
    g = [None] * 16
    for i in range(16):
        t = np.eye(4)
        t[:3, :3] = rots[i]
        t[:3, 3] = joints[i] - (joints[PARENTS[i]] if i else 0)
        g[i] = t if i == 0 else g[PARENTS[i]] @ t
    posed_joints = np.array([gi[:3, 3] for gi in g])
    a = []
    for i in range(16):
        ai = g[i].copy()
        ai[:3, 3] -= g[i][:3, :3] @ joints[i]
        a.append(ai)
    a = np.array(a)
    tv = np.einsum("vj,jab->vab", m["weights"], a)
    hom = np.concatenate([v_posed, np.ones((v_posed.shape[0], 1))], 1)
    verts = np.einsum("vab,vb->va", tv, hom)[:, :3] + trans
    all21 = np.concatenate([posed_joints + trans, verts[TIPS]])[OPENPOSE]
    return verts, all21


def main():
    out_pkl, protocol, pose_path, expected_path = sys.argv[1:5]
    m = random_model(11)
    with open(out_pkl, "wb") as f:
        pickle.dump(m, f, protocol=int(protocol))
    p = json.load(open(pose_path))
    verts, joints = forward(m, np.array(p["pose"]), np.array(p["betas"]), np.array(p["trans"]))
    json.dump({"vertices": verts.tolist(), "joints": joints.tolist()}, open(expected_path, "w"))


if __name__ == "__main__":
    main()
