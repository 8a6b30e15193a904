"""Hand-made, really rendered frames in the REAL275 / CAMERA25 / Wild6D layouts, for the dataset-reader tests.

Simple procedural meshes (boxes and cylinders) in the NOCS frame are posed with known (s, R, t) and rendered
with ``ivfc_tools.gl.renderer.Renderer``: colour, depth, instance mask and ``_coord.png`` are real renders,
the label pkls / gts / annotations hold the poses used to render. ``build()`` writes everything once per
process (one GL context per process) and returns the root and the ground truth.
"""
from __future__ import annotations

import atexit
import json
import pickle
import shutil
import tempfile
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image
from scipy.spatial.transform import Rotation

from ivfc_tools import conventions as cv

W, H = cv.NOCS_IMAGE_SIZE
WILD_K = np.array([[600.0, 0.0, 241.0], [0.0, 601.0, 318.5], [0.0, 0.0, 1.0]])


def _nocs(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    mesh.apply_scale(1.0 / np.linalg.norm(hi - lo))
    return mesh


def _cyl(r, h, at=(0, 0, 0), axis="y"):
    m = trimesh.creation.cylinder(radius=r, height=h, sections=32)
    if axis == "y":
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    elif axis == "x":
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    m.apply_translation(at)
    return m


def _box(ext, at=(0, 0, 0)):
    m = trimesh.creation.box(ext)
    m.apply_translation(at)
    return m


def category_meshes() -> dict[str, trimesh.Trimesh]:
    """One NOCS-frame mesh per category (y up, mug handle +x, camera lens +x, laptop hinge at -x)."""
    cat = trimesh.util.concatenate
    return {
        "bottle": _nocs(cat([_cyl(0.25, 0.7, (0, -0.15, 0)), _cyl(0.1, 0.35, (0, 0.35, 0))])),
        "bowl": _nocs(cat([_cyl(0.5, 0.25, (0, 0.05, 0)), _cyl(0.3, 0.1, (0, -0.12, 0))])),
        "camera": _nocs(cat([_box([0.5, 0.4, 0.8]), _cyl(0.13, 0.3, (0.38, 0.0, 0.1), axis="x")])),
        "can": _nocs(_cyl(0.3, 0.8)),
        "laptop": _nocs(cat([_box([0.9, 0.05, 0.7], (0, -0.2, 0)), _box([0.05, 0.6, 0.7], (-0.45, 0.08, 0))])),
        "mug": _nocs(cat([_cyl(0.3, 0.7), _box([0.3, 0.35, 0.08], (0.4, 0.0, 0.0))])),
    }


def _write_png(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr).save(path)


def _pose(rng, x, z):
    """A pose looking down at a standing object: random yaw, 20-50 deg tilt toward the camera."""
    R = (Rotation.from_euler("x", -rng.uniform(20, 50), degrees=True)
         * Rotation.from_euler("y", rng.uniform(0, 360), degrees=True)).as_matrix()
    t = np.array([x, rng.uniform(-0.04, 0.04), z])
    return R, t


class Writer:
    """Renders scenes and writes them in the dataset layouts; ``truth[(dataset, split, frame)][inst] = (s, R, t)``."""

    def __init__(self, root: Path, renderer):
        self.root = root
        self.r = renderer
        self.meshes = category_meshes()
        for c, m in self.meshes.items():
            self.r.add_mesh(c, m)
        self.r.add_mesh("distractor", _nocs(_box([0.7, 0.5, 0.4])))
        self.truth: dict[tuple[str, str, str], dict[int, tuple[float, np.ndarray, np.ndarray]]] = {}
        self.real_sizes: dict[str, float] = {}

    # --------------------------------------------------------------- models
    def real_model(self, split: str, name: str, cat: str, diag: float) -> None:
        d = self.root / "obj_models" / f"real_{split}"
        d.mkdir(parents=True, exist_ok=True)
        m = self.meshes[cat].copy()
        m.apply_scale(diag)
        m.export(d / f"{name}.obj")
        np.savetxt(d / f"{name}.txt", m.extents[None])
        self.real_sizes[name] = diag

    def camera_model(self, split: str, cat: str, model_id: str) -> None:
        d = self.root / "obj_models" / split / cv.SYNSETS[cat] / model_id
        d.mkdir(parents=True, exist_ok=True)
        m = self.meshes[cat].copy()
        m.vertices = m.vertices * np.array([1.0, 1.0, -1.0])  # CAMERA models are z-flipped in the file
        m.export(d / "model.obj")
        np.savetxt(d / "bbox.txt", np.stack([m.bounds[1], m.bounds[0]]))

    # --------------------------------------------------------------- frames
    def render(self, objects, K, width, height):
        """objects: [(inst_id, mesh key, s, R, t)] -> (color, depth_mm uint16, ids uint8 255 bg, coord png)."""
        from ivfc_tools.gl.renderer import Posed

        self.r.resize(width, height)
        posed = [Posed(key, s, R, t) for _, key, s, R, t in objects]
        sc = self.r.render_scene(posed, K)
        color = self.r.rgb(posed, K, [("directional", np.ones(3), np.array([0.3, 1.0, 1.0]), 3.0)],
                           ambient=0.4, bg_color=(90, 110, 130))
        ids = np.full((height, width), cv.MASK_BACKGROUND, np.uint8)
        for k, (inst, *_rest) in enumerate(objects):
            ids[sc.ids == k] = inst
        depth_mm = np.rint(sc.depth * 1000.0).astype(np.uint16)
        coord = cv.encode_coord(sc.coords, sc.ids >= 0)
        return color, depth_mm, ids, coord

    def nocs_frame(self, dataset: str, split: str, frame: str, objects, *, label=True, handle_visibility=None):
        """objects: [(inst_id, cat or 'distractor', model name, s, R, t)]; writes the frame (+ label pkl, gts)."""
        camera = dataset == "camera25"
        K = cv.CAMERA25_K if camera else cv.REAL275_K
        sub = "CAMERA" if camera else "Real"
        color, depth, ids, coord = self.render([(o[0], o[1], o[3], o[4], o[5]) for o in objects], K, W, H)
        base = self.root / sub / split / frame
        _write_png(Path(f"{base}_color.png"), color)
        _write_png(Path(f"{base}_depth.png"), cv.encode_camera_depth(depth) if camera else depth)
        _write_png(Path(f"{base}_mask.png"), np.repeat(ids[..., None], 3, axis=2))
        _write_png(Path(f"{base}_coord.png"), coord)
        lines = []
        for inst, cat, model, *_ in objects:
            cls = 0 if cat == "distractor" else cv.CLASS_IDS[cat]
            syn = cv.DISTRACTOR_SYNSETS[0] if cat == "distractor" else cv.SYNSETS[cat]
            lines.append(f"{inst} {cls} {syn} {model}" if camera else f"{inst} {cls} {model}")
        Path(f"{base}_meta.txt").write_text("\n".join(lines) + "\n")
        ann = [o for o in objects if o[1] != "distractor" and (ids == o[0]).any()]
        self.truth[(dataset, split, frame)] = {o[0]: (o[3], o[4], o[5]) for o in ann}
        hv = handle_visibility or {}
        boxes = [cv.bbox_xyxy_to_yxyx(cv.mask_bbox_xyxy(ids == o[0])) for o in ann]
        if label:
            lab = {"class_ids": [cv.CLASS_IDS[o[1]] for o in ann], "instance_ids": [o[0] for o in ann],
                   "model_list": [o[2] for o in ann], "bboxes": np.array(boxes, dtype=np.int64),
                   "scales": np.array([o[3] for o in ann]), "rotations": np.array([o[4] for o in ann]),
                   "translations": np.array([o[5] for o in ann])}
            with open(f"{base}_label.pkl", "wb") as f:
                pickle.dump(lab, f)
        gts_data = {("real275", "test"): "real_test", ("camera25", "val"): "val"}.get((dataset, split))
        if gts_data:
            g = self.root / "gts" / gts_data / f"results_{gts_data}_{frame.replace('/', '_')}.pkl"
            g.parent.mkdir(parents=True, exist_ok=True)
            order = list(reversed(range(len(ann))))  # gts order differs from the mask order: matching needed
            gts = {"gt_class_ids": np.array([cv.CLASS_IDS[ann[k][1]] for k in order]),
                   "gt_bboxes": np.array([boxes[k] for k in order]),
                   "gt_RTs": np.array([cv.sRT_matrix(ann[k][3], ann[k][4], ann[k][5]) for k in order]),
                   "handle_visibility": np.array([int(hv.get(ann[k][0], 1)) for k in order])}
            with open(g, "wb") as f:
                pickle.dump(gts, f)

    def wild6d_video(self, cat: str, seq: str, obj: str, n_frames: int, rng, flip_frames=()):
        video = self.root / "test_set" / cat / seq / obj
        (video / "images").mkdir(parents=True, exist_ok=True)
        (video / "metadata").write_text(json.dumps({"K": WILD_K.T.reshape(-1).tolist(), "w": 480, "h": 640}))
        s = 0.14
        anns, lines = [], []
        for n in range(n_frames):
            R, t = _pose(rng, rng.uniform(-0.03, 0.03), rng.uniform(0.45, 0.6))
            color, depth, ids, _ = self.render([(1, cat, s, R, t)], WILD_K, 480, 640)
            name = str(n)  # Wild6D frame files are named by their unpadded index
            Image.fromarray(color).save(video / "images" / f"{name}.jpg", quality=92)
            m = np.where(ids == 1, 255, 0).astype(np.uint8)
            _write_png(video / "images" / f"{name}-mask.png", np.repeat(m[..., None], 3, axis=2))
            _write_png(video / "images" / f"{name}-depth.png", depth)
            R_ann = R @ np.diag([1.0, 1.0, -1.0]) if n in flip_frames else R
            size = s * cv.nocs_extents(self.meshes[cat].vertices)
            anns.append({"name": f"{cat}/{seq}/{obj}/{name}", "class_id": cv.CLASS_IDS[cat], "rotation": R_ann,
                         "translation": t, "size": size})
            self.truth[("wild6d", "test", f"{cat}/{seq}/{obj}/{name}")] = {1: (s, R, t)}
            lines.append(f"/data/Wild6D/test_set/{cat}/{seq}/{obj}/rgbd/{n}.jpg")
        p = self.root / "test_set" / "pkl_annotations" / cat / f"{cat}-{seq}-{obj}.pkl"
        p.parent.mkdir(parents=True, exist_ok=True)
        with open(p, "wb") as f:
            pickle.dump({"annotations": anns, "num_frames": n_frames}, f)
        lst = self.root / "test_set" / f"test_list_{cat}.txt"
        with open(lst, "a") as f:
            f.write("\n".join(lines) + "\n")


def _scene(rng, cats, models, z=(0.6, 0.8), s_range=(0.14, 0.2), first_id=1):
    xs = np.linspace(-0.16, 0.16, len(cats))
    out = []
    for k, (c, m) in enumerate(zip(cats, models)):
        R, t = _pose(rng, xs[k] + rng.uniform(-0.01, 0.01), rng.uniform(*z))
        out.append((first_id + k, c, m, float(rng.uniform(*s_range)), R, t))
    return out


def write_all(root: Path, renderer) -> Writer:
    rng = np.random.default_rng(7)
    w = Writer(root, renderer)
    real_train = {"bottle": "bottle_red", "bowl": "bowl_white", "mug": "mug_blue", "laptop": "laptop_air",
                  "camera": "camera_canon", "can": "can_cola"}
    real_test = {"bottle": "bottle_shampoo", "mug": "mug_white", "camera": "camera_dslr", "can": "can_tea"}
    for c, n in real_train.items():
        w.real_model("train", n, c, float(rng.uniform(0.14, 0.22)))
    for c, n in real_test.items():
        w.real_model("test", n, c, float(rng.uniform(0.14, 0.22)))
    w.real_model("train", "can_tiny", "can", 0.012)
    cam_ids = {c: f"{c}{i:02d}abc" for i, c in enumerate(cv.CATEGORIES)}
    for split in ("train", "val"):
        for c in cv.CATEGORIES:
            w.camera_model(split, c, cam_ids[c])

    def real(cats, split):
        names = real_train if split == "train" else real_test
        return [names[c] for c in cats], None

    # REAL275 train: 4 good frames of 3 objects (scale = the real model's metric diagonal)
    for k, cats in enumerate([("bottle", "mug", "laptop"), ("bowl", "camera", "can"), ("mug", "bottle", "can"),
                              ("laptop", "bowl", "camera")]):
        models = [real_train[c] for c in cats]
        objs = _scene(rng, cats, models)
        objs = [(i, c, m, w.real_sizes[m], R, t) for i, c, m, _, R, t in objs]
        w.nocs_frame("real275", "train", f"scene_1/{k:04d}", objs)
    # an oversized instance (box > 600x440 -> the frame is dropped) and a tiny one (< 64 depth pixels)
    # (REAL275 models are metric: s is always the model's diagonal)
    R, t = _pose(rng, 0.0, 0.1)
    lap = real_train["laptop"]
    w.nocs_frame("real275", "train", "scene_2/0000", [(1, "laptop", lap, w.real_sizes[lap], R, t)])
    objs = _scene(rng, ("bottle", "mug"), [real_train["bottle"], real_train["mug"]])
    objs = [(i, c, m, w.real_sizes[m], R, t) for i, c, m, _, R, t in objs]
    R, t = _pose(rng, 0.1, 1.2)
    objs.append((3, "can", "can_tiny", 0.012, R, t))
    w.nocs_frame("real275", "train", "scene_2/0001", objs)
    # REAL275 test with gts (handle of the mug not visible in frame 0)
    for k, cats in enumerate([("mug", "bottle", "camera"), ("can", "mug")]):
        models = [real_test[c] for c in cats]
        objs = [(i, c, m, w.real_sizes[m], R, t) for i, c, m, _, R, t in _scene(rng, cats, models)]
        w.nocs_frame("real275", "test", f"scene_1/{k:04d}", objs, label=(k == 1),
                     handle_visibility={1: 0} if k == 0 else None)
    # CAMERA25 train / val, with a distractor (class 0)
    for split, n in (("train", 3), ("val", 2)):
        for k in range(n):
            cats = [cv.CATEGORIES[(3 * k + j + (split == "val")) % 6] for j in range(3)]
            objs = _scene(rng, cats, [cam_ids[c] for c in cats])
            R, t = _pose(rng, 0.0, 1.1)
            objs.append((7, "distractor", "d1", 0.3, R, t + np.array([0.0, -0.2, 0.0])))
            w.nocs_frame("camera25", split, f"{k:05d}/0000", objs, label=(split == "train"))
    # Wild6D: one mug video of 3 frames, frame 1 annotated with det(R) = -1; one bowl video
    w.wild6d_video("mug", "0001", "1", 3, rng, flip_frames=(1,))
    w.wild6d_video("bowl", "0002", "1", 2, rng)
    return w


_BUILT: dict[str, tuple[Path, dict]] = {}


def build() -> tuple[Path, dict]:
    """(root, truth) of the fixture dataset, written once per process into a temp dir (read-only use!)."""
    if "root" not in _BUILT:
        from ivfc_tools.gl.renderer import Renderer

        tmp = Path(tempfile.mkdtemp(prefix="ivfc_ds_fixture_"))
        atexit.register(shutil.rmtree, tmp, True)
        with Renderer(W, H) as r:
            w = write_all(tmp / "data", r)
        _BUILT["root"] = (tmp / "data", w.truth)
    return _BUILT["root"]


def copy_root(dst: Path) -> Path:
    """A private, writable copy of the fixture dataset (for tests that remove or break files)."""
    root, _ = build()
    shutil.copytree(root, dst)
    return dst
