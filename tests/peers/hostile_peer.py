"""Hostile DDS peer for tests/fuzz_node.rs: Eclipse Cyclone DDS (Python), loopback only.

    hostile_peer.py typed DOMAIN N DIR    N hostile messages of each input type the node reads
    hostile_peer.py raw DOMAIN N DIR      N random CDR payloads under each input's type name
    hostile_peer.py check DOMAIN 0 DIR    one valid request; its answer is checked

DIR holds valid.jpg and valid.png (96 x 96, written by the test); forged images are made from
them. Every mode ends with a valid request (task, wrist pose and image in one frame) and prints
one JSON object: what was sent, the answers received meanwhile, the checked final answer and the
node's last diagnostics counters. The test runs two nodes, as image_transport subscribers take
one transport each: one reads the raw images (diagnostics on /diagnostics), the other the
compressed ones (diagnostics on /diagnostics_compressed, printed as "diagnostics_compressed").
"""
import json
import math
import os
import random
import struct
import sys
import time
import zlib

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import ros_types as rt  # noqa: E402  (sets CYCLONEDDS_URI before cyclonedds starts)
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402

MODE, DOMAIN, N, DIR = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
rng = random.Random(17)
FRAME = "camera_color_optical_frame"
W = H = 96
PIXELS = bytes((x * 2) % 256 if c == 0 else (y * 2) % 256 if c == 1 else 128 for y in range(H) for x in range(W) for c in range(3))
VALID_JPEG = open(os.path.join(DIR, "valid.jpg"), "rb").read()
VALID_PNG = open(os.path.join(DIR, "valid.png"), "rb").read()

TOPICS = {
    "image": ("rt/camera/image_raw", "sensor_msgs/Image", rt.Image, rt.BEST_EFFORT),
    "compressed": ("rt/camera/image_raw/compressed", "sensor_msgs/CompressedImage", rt.CompressedImage, rt.BEST_EFFORT),
    "task": ("rt/sight/task", "std_msgs/String", rt.String, rt.RELIABLE),
    "detections": ("rt/hand_detections", "vision_msgs/Detection2DArray", rt.Detection2DArray, rt.RELIABLE),
    "wrist": ("rt/hand/wrist_pose", "geometry_msgs/PoseStamped", rt.PoseStamped, rt.RELIABLE),
}

dp = DomainParticipant(DOMAIN)
raw = MODE == "raw"
writers, blobs = {}, {}
for k, (topic, ros_name, typ, qos) in TOPICS.items():
    t = blobs.setdefault(k, rt.blob_type(ros_name)) if raw else typ
    writers[k] = DataWriter(dp, Topic(dp, topic, t), qos=qos)
traj_r = DataReader(dp, Topic(dp, "rt/sight/trajectories", rt.HoiTrajectories), qos=rt.RELIABLE)
diag_topic = Topic(dp, "rt/diagnostics", rt.DiagnosticArray)
diag_r = DataReader(dp, diag_topic, qos=rt.RELIABLE)
diag_c = DataReader(dp, Topic(dp, "rt/diagnostics_compressed", rt.DiagnosticArray), qos=rt.RELIABLE)
for k, w in writers.items():
    rt.wait_matched(w, f"the {k} writer")
rt.wait_matched(traj_r, "the trajectory reader")
time.sleep(0.5)

answers = []  # (stamp, message)
diag, diag_compressed = {}, {}


def poll():
    for m in traj_r.take(50):
        if isinstance(m, rt.HoiTrajectories):
            answers.append(((m.header.stamp.sec, m.header.stamp.nanosec), m))
    for d in diag_r.take(50):
        if isinstance(d, rt.DiagnosticArray):
            diag.update(rt.counters(d))
    for d in diag_c.take(50):
        if isinstance(d, rt.DiagnosticArray):
            diag_compressed.update(rt.counters(d))


def header(sec, nsec=0, frame=FRAME):
    return rt.Header(stamp=rt.Time(sec=sec, nanosec=nsec), frame_id=frame)


def valid_image(sec, nsec=0):
    return rt.Image(header=header(sec, nsec), height=H, width=W, encoding="rgb8", is_bigendian=0, step=W * 3, data=list(PIXELS))


def pose(x, y, z, frame=FRAME):
    return rt.PoseStamped(header=header(0, 0, frame), pose=rt.Pose(position=rt.Point(x=x, y=y, z=z), orientation=rt.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)))


def ugly_text(n):
    alphabet = "abc \n\r\t\x1b[31m\x00\x07\u202e\u00e9\u4e2d\U0001f600\\'\""
    return "".join(rng.choice(alphabet) for _ in range(n))


# --- forged and hostile payloads ---------------------------------------------------------
def sof_offset(jpeg):
    i = 2
    while i < len(jpeg) - 4:
        assert jpeg[i] == 0xFF, "not a marker"
        marker, length = jpeg[i + 1], struct.unpack(">H", jpeg[i + 2:i + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2):
            return i
        i += 2 + length
    raise ValueError("no SOF")


def forged_jpeg(w, h, garbage=29000):
    """The valid JPEG's headers with its SOF claiming w x h and its scan replaced by garbage."""
    j = bytearray(VALID_JPEG)
    o = sof_offset(j)
    j[o + 5:o + 9] = struct.pack(">HH", h, w)
    sos = j.index(b"\xff\xda")
    sos_len = struct.unpack(">H", j[sos + 2:sos + 4])[0]
    body = bytes(rng.randrange(256) for _ in range(garbage)).replace(b"\xff", b"\xfe")
    return bytes(j[:sos + 2 + sos_len]) + body + b"\xff\xd9"


def png_chunk(kind, data):
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def grey_png(side):
    """A side x side 8-bit grey PNG of zeros: a few hundred KB that decodes to side^2 bytes."""
    z = zlib.compressobj(9)
    row = b"\x00" * (side + 1)
    parts = [z.compress(row) for _ in range(side)]
    idat = b"".join(parts) + z.flush()
    ihdr = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", idat) + png_chunk(b"IEND", b"")


def hostile_image(i):
    kind = i % 8
    w, h = rng.choice([0, 1, 7, 96, 4097, 65535, 2**32 - 1]), rng.choice([0, 1, 5, 96, 3073, 2**31])
    if kind == 0:  # unknown or hostile encoding
        return rt.Image(header=header(1, i), height=H, width=W, encoding=rng.choice(["yuv422", "16UC1", "", ugly_text(40), "rgb8\n"]), is_bigendian=0, step=W * 3, data=list(PIXELS[:300]))
    if kind == 1:  # step smaller than a row
        return rt.Image(header=header(1, i), height=H, width=W, encoding="rgb8", is_bigendian=0, step=rng.choice([0, 1, W * 3 - 1]), data=list(PIXELS[:500]))
    if kind == 2:  # data shorter or longer than step x height
        n = rng.choice([0, 10, W * 3 * H - 1, W * 3 * H + 7])
        return rt.Image(header=header(1, i), height=H, width=W, encoding="rgb8", is_bigendian=0, step=W * 3, data=list((PIXELS * 2)[:n]))
    if kind == 3:  # absurd sizes with little data
        return rt.Image(header=header(1, i), height=h, width=w, encoding=rng.choice(["rgb8", "mono8", "bgra8"]), is_bigendian=1, step=rng.choice([0, w, 3 * w % 2**32]), data=list(PIXELS[:rng.randrange(200)]))
    if kind == 4:  # over max_image_pixels with consistent step but (necessarily) short data
        return rt.Image(header=header(1, i), height=3073, width=4097, encoding="mono8", is_bigendian=0, step=4097, data=list(PIXELS[:1000]))
    if kind == 5:  # step x height overflowing 32 bits
        return rt.Image(header=header(1, i), height=2**16, width=2**16, encoding="rgba8", is_bigendian=0, step=2**18, data=[])
    if kind == 6:  # control characters in the frame id
        return rt.Image(header=header(1, i, "cam\nFORGED-LINE ERROR\x1b[2J"), height=H, width=W, encoding="rgb8", is_bigendian=0, step=W * 3 + 1, data=list(PIXELS))
    return rt.Image(header=header(1, i), height=1, width=1, encoding="mono8", is_bigendian=0, step=1, data=[0])  # smallest valid image (crops are padded)


FORGED = [list(forged_jpeg(13000, 13000)), list(forged_jpeg(65535, 65535)), list(forged_jpeg(4097, 3073, 500))]
BOMB = list(grey_png(16384))


def hostile_compressed(i):
    kind = i % 8
    fmt = rng.choice(["jpeg", "rgb8; jpeg compressed bgr8", "png"])
    if kind == 0:
        return rt.CompressedImage(header=header(2, i), format="jpeg", data=FORGED[i // 8 % len(FORGED)])
    if kind == 1:
        return rt.CompressedImage(header=header(2, i), format="png", data=BOMB)
    if kind == 2:  # garbage
        return rt.CompressedImage(header=header(2, i), format=fmt, data=[rng.randrange(256) for _ in range(rng.randrange(2000))])
    if kind == 3:  # truncated valid images
        src = rng.choice([VALID_JPEG, VALID_PNG])
        return rt.CompressedImage(header=header(2, i), format="jpeg" if src is VALID_JPEG else "png", data=list(src[:rng.randrange(len(src))]))
    if kind == 4:  # format the wrong way round or unknown, with control characters
        return rt.CompressedImage(header=header(2, i), format=rng.choice(["png", "webp", "", ugly_text(30)]), data=list(VALID_JPEG))
    if kind == 5:  # valid headers, corrupted scan (decodes to garbage or fails)
        j = bytearray(VALID_JPEG)
        for _ in range(20):
            p = rng.randrange(len(j) // 2, len(j) - 2)
            j[p] = rng.randrange(256)
        return rt.CompressedImage(header=header(2, i), format="jpeg", data=list(j))
    if kind == 6:  # PNG with a bad CRC in its header chunk
        p = bytearray(VALID_PNG)
        p[29] ^= 0xFF
        return rt.CompressedImage(header=header(2, i), format="png", data=list(p))
    return rt.CompressedImage(header=header(2, i), format="jpeg", data=[])


def hostile_task(i):
    kind = i % 6
    if kind == 0:
        return rt.String(data="x" * rng.choice([257, 1000, 65536]))
    if kind == 1:
        return rt.String(data="pour kettle\nFORGED-LINE INFO answered in 0.01 s\x1b[2J")
    if kind == 2:
        return rt.String(data=rng.choice(["", " ", "\n\t ", "\x00"]))
    if kind == 3:
        return rt.String(data=ugly_text(rng.randrange(1, 300)))
    if kind == 4 and i % 300 == 4:
        return rt.String(data="y" * (1 << 20))  # 1 MB, a few times only
    return rt.String(data=ugly_text(rng.randrange(1, 40)))


def hostile_detections(i):
    kind = i % 5
    c = [float("nan"), float("inf"), -1e308, 1e308, -1.0, 48.0, 1e9][i % 7]
    det = lambda x, y, cls="hand", frame=FRAME: rt.Detection2D(  # noqa: E731
        header=header(0, 0, frame),
        results=[rt.ObjectHypothesisWithPose(hypothesis=rt.ObjectHypothesis(class_id=cls, score=rng.choice([float("nan"), 0.5, -1e300])), pose=rt.PoseWithCovariance(pose=pose(0, 0, 0).pose, covariance=[float("nan")] * 36))],
        bbox=rt.BoundingBox2D(center=rt.Pose2D(position=rt.Point2D(x=x, y=y), theta=float("nan")), size_x=-1.0, size_y=float("inf")),
        id=ugly_text(10),
    )
    if kind == 0:
        return rt.Detection2DArray(header=header(0), detections=[det(c, c)])
    if kind == 1:
        return rt.Detection2DArray(header=header(0, 0, "other_camera"), detections=[det(48.0, 48.0, frame="other_camera")])
    if kind == 2:
        return rt.Detection2DArray(header=header(0), detections=[det(rng.uniform(-1e6, 1e6), rng.uniform(-1e6, 1e6)) for _ in range(rng.randrange(1, 200))])
    if kind == 3:
        return rt.Detection2DArray(header=header(0, 0, ugly_text(20)), detections=[])
    return rt.Detection2DArray(header=header(0), detections=[det(48.0, 48.0, ugly_text(8))])


def hostile_wrist(i):
    kind = i % 5
    if kind == 0:
        return pose(float("nan"), 0.0, 0.4)
    if kind == 1:
        return pose(1e308, 1e308, 0.0)
    if kind == 2:
        return pose(0.0, 0.0, rng.choice([10.5, -1e6, float("inf")]))
    if kind == 3:
        return pose(0.05, 0.02, 0.45, rng.choice(["base_link", "other_camera", ugly_text(12)]))
    return pose(0.0, 0.0, 0.3, FRAME)  # plausible: may anchor interim answers


def random_blob():
    n = rng.choice([0, 1, 3, 4, 8, 16, 64, 300, 4096, rng.randrange(20000)])
    b = bytearray(rng.randrange(256) for _ in range(n))
    if n >= 8 and rng.random() < 0.5:  # a plausible-looking prefix: a huge or tiny string length
        b[0:4] = struct.pack("<I", rng.choice([0, 1, 2**31, 2**32 - 1, 7]))
    return list(b)


sent = {k: 0 for k in TOPICS}
valid_images_sent = 0
flood_answers = 0
t_start = time.time()
if MODE in ("typed", "raw"):
    makers = {"image": hostile_image, "compressed": hostile_compressed, "task": hostile_task, "detections": hostile_detections, "wrist": hostile_wrist}
    last_valid = 0.0
    for i in range(N):
        for k in TOPICS:
            if raw:
                writers[k].write(blobs[k](data=random_blob()))
            else:
                writers[k].write(makers[k](i))
            sent[k] += 1
        # Valid images keep arriving at about 5 Hz during the typed flood: they must be answered.
        if not raw and time.time() - last_valid > 0.2:
            writers["image"].write(valid_image(1900000000, valid_images_sent))
            # And valid compressed ones for the node reading that transport.
            writers["compressed"].write(rt.CompressedImage(header=header(1900000000, valid_images_sent), format="jpeg", data=list(VALID_JPEG)))
            valid_images_sent += 1
            last_valid = time.time()
        if i % 20 == 0:
            poll()
        time.sleep(0.002)
    flood_seconds = time.time() - t_start
    t_end = time.time() + 2.0
    while time.time() < t_end:
        poll()
        time.sleep(0.05)
    flood_answers = sum(1 for s, _ in answers if s[0] == 1900000000)
    # Hostile images that decode (a 1 x 1 image, a corrupted scan) are answerable images too and
    # compete with the valid ones for the newest-image mailbox: these count every flood answer.
    flood_answers_any = sum(1 for s, _ in answers if s[0] in (1, 2, 1900000000))
else:
    flood_seconds = 0.0
    flood_answers_any = 0

# --- the valid request: task, wrist pose and image in one frame -----------------------------
# (After `raw` the test runs `check` in a fresh process: one process cannot hold two types of one name.)
result = None
if not raw:
    t0 = time.time()
    k = 0
    while time.time() - t0 < 90 and result is None:
        writers["task"].write(rt.String(data="pour kettle"))
        writers["wrist"].write(pose(0.05, 0.02, 0.45))
        time.sleep(0.2)
        writers["image"].write(valid_image(2000000000, k))
        # The same image compressed, for the node reading that transport (it reports its
        # counters with its answers).
        writers["compressed"].write(rt.CompressedImage(header=header(2000000000, k), format="jpeg", data=list(VALID_JPEG)))
        t1 = time.time()
        while time.time() - t1 < 8 and result is None:
            poll()
            for s, m in answers:
                if s == (2000000000, k):
                    result = m
            time.sleep(0.05)
        k += 1
    time.sleep(1.0)
    poll()


def finite_answer(m):
    vals = []
    for s in m.samples:
        for h in s.hands:
            for p in h.wrist:
                vals += [p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.w]
            for j in h.joints:
                vals += [j.x, j.y, j.z]
        for p in list(s.object.base) + list(s.object.moving):
            vals += [p.position.x, p.position.y, p.position.z]
    return len(vals) > 0 and all(math.isfinite(v) for v in vals)


# Both nodes' counters (diagnostics come at 1 Hz; a reader of this process may match late).
t_diag = time.time()
while not raw and (not diag or not diag_compressed) and time.time() - t_diag < 10:
    poll()
    time.sleep(0.1)

out = {"mode": MODE, "sent": sent, "flood_seconds": round(flood_seconds, 1), "valid_images_during_flood": valid_images_sent, "answers_during_flood": flood_answers, "answers_during_flood_any_image": flood_answers_any, "answers": len(answers), "diagnostics": diag, "diagnostics_compressed": diag_compressed}
if result is not None:
    w0 = result.samples[0].hands[0].wrist[0].position
    out["final"] = {"task": result.task, "frame_id": result.header.frame_id, "anchor": result.info.anchor, "finite": finite_answer(result), "first_wrist": [w0.x, w0.y, w0.z], "frames": result.frames}
print(json.dumps(out))
