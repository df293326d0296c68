"""Pieces the HOI4D and H2O fixture generators share: a fake MANO pair written with the real
pickler (the right model of mano_reference.py and a left model that is its mirror image with the
released MANO_LEFT's shapedirs flaw, smplx issue 48), the numpy forward pass, small meshes and
images."""
import os
import pickle

import numpy as np
from PIL import Image

import mano_reference as mr

MIRROR = np.array([-1.0, 1.0, 1.0])


def left_of(right):
    """The mirror image of a right MANO model, as MANO_LEFT.pkl is, including its flaw: the x
    component of shapedirs is the right model's instead of its negation."""
    m = np.array([-1.0, 1.0, 1.0])
    pd = right["posedirs"].reshape(778, 3, 15, 3, 3)
    sign = m[None, :, None, None, None] * m[None, None, None, :, None] * m[None, None, None, None, :]
    left = dict(right)
    left["v_template"] = right["v_template"] * m
    left["shapedirs"] = right["shapedirs"].copy()  # the flaw: x not negated
    left["posedirs"] = (pd * sign).reshape(778, 3, 135)
    left["f"] = right["f"][:, [0, 2, 1]].copy()
    left["hands_mean"] = (right["hands_mean"].reshape(15, 3) * np.array([1.0, -1.0, -1.0])).ravel()
    return left


def fixed_left(left):
    """The left model with the known fix (the x component of shapedirs negated)."""
    out = dict(left)
    sd = left["shapedirs"].copy()
    sd[:, 0, :] *= -1
    out["shapedirs"] = sd
    return out


def write_mano(mano_dir):
    """Writes MANO_RIGHT.pkl and MANO_LEFT.pkl; returns (right, fixed left) for the forward pass."""
    os.makedirs(mano_dir, exist_ok=True)
    right = mr.random_model(11)
    left = left_of(right)
    for name, m in (("MANO_RIGHT.pkl", right), ("MANO_LEFT.pkl", left)):
        with open(os.path.join(mano_dir, name), "wb") as f:
            pickle.dump(m, f, protocol=2)
    return right, fixed_left(left)


def hand_truth(model, pose, betas, trans):
    """Wrist (J0(betas) + trans) and the 21 OpenPose joints of the numpy MANO forward pass."""
    verts, joints = mr.forward(model, np.asarray(pose, float), np.asarray(betas, float), np.asarray(trans, float))
    return joints[0], joints


def box(size, centre=(0.0, 0.0, 0.0)):
    """A closed box mesh (8 vertices, 12 outward triangles)."""
    s = np.asarray(size) / 2.0
    c = np.asarray(centre)
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * s + c
    # A slight, fixed irregularity, so that no rotation maps the vertex set onto itself and a
    # vertex-set comparison is as strict as a vertex-by-vertex one.
    v += np.arange(24).reshape(8, 3) * 1e-3 * np.array([1.0, 0.7, 0.4])
    f = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    return v, np.array(f)


def write_obj(path, v, f):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as fh:
        for p in v:
            fh.write("v %.9f %.9f %.9f\n" % tuple(p))
        for t in f:
            fh.write("f %d %d %d\n" % tuple(int(i) + 1 for i in t))


def write_image(path, w, h, seed, fmt):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    r = np.random.default_rng(seed)
    img = (r.random((h, w, 3)) * 255).astype(np.uint8)
    Image.fromarray(img).save(path, format=fmt)


def rigid(rot, t):
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = t
    return m


def apply(m, v):
    return v @ m[:3, :3].T + m[:3, 3]
