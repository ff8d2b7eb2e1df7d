"""Self-supervised grasp data on generated mushroom beds, after VGN's recipe (Breyer et al. 2020).

Per scene ``k`` of a run (its seed is ``SeedSequence([seed, k])``, so every scene is
reproducible on its own and the order the workers finish in does not matter):

1. a bed of 1-``max_mushrooms`` mushrooms from ``generate_bed`` (clusters included), one in
   ``single_fraction`` a single mushroom;
2. the perception scan of it (``perception.scan_scene``: simulated noisy depth camera, ICP,
   TSDF fusion), giving VGN's 40^3 grid and the fused point cloud with normals;
3. ``points`` surface points of that cloud (VGN: points whose normal has z > -0.1), a share
   ``mushroom_fraction`` of them on mushrooms (higher than ``MUSHROOM_MIN_HEIGHT_M`` above the
   casing; VGN's uniform draw would spend most trials on bare casing);
4. VGN's grasp for each: approach along the inward normal, the fingers' tips a depth
   ``d ~ U(-0.1 L, 1.1 L)`` past the surface (L the finger length, so the TCP lies
   ``d - (L - TCP_FROM_FINGER_BASE)`` past it), ``yaws`` rotations about the approach in [0, pi),
   each a simulated trial (``trial.py``) from the same start state with the gripper fully open
   (``opening: full``, VGN's), or (``opening: cap``) opened as the harvest opens it on the
   mushroom nearest the point in the top view (``task.grasp_opening_m``: its cap plus 1 cm), so
   that a cap between touching neighbours is labelled for the hand that will grasp it;
5. VGN's label for the point: success if any yaw succeeded, with the orientation and width of
   the middle of the widest run of successful yaws (circularly: a yaw of pi is the yaw 0 grasp
   with the fingers swapped).

On-disk format (``DIR/``):

- ``meta.json``: the recipe (all ``DataRecipe`` fields), the seed, the grid's size;
- ``scene_00000.npz`` ... one per scene, written atomically (a temporary file renamed), so an
  interrupted run resumes by skipping the scenes present. Arrays:

  ``grid``       (R, R, R) float32  VGN's TSDF grid ((tsdf + 1) / 2, 0 unobserved), index (x, y, z)
  ``origin``     (3,) float64       world position of the grid's lower corner (m)
  ``voxel_m``    ()  float64        voxel edge (m)
  ``position``   (P, 3) float64     TCP of each point's grasp, world (m)
  ``orientation`` (P, 4) float64    hand quaternion [x, y, z, w] (+z approach, fingers along y)
  ``width``      (P,) float64       opening after closing of the chosen yaw (m; 0 for failures)
  ``label``      (P,) int8          1 success, 0 failure
  ``trial_outcome`` (P, Y) int8     every yaw's outcome, an index into ``trial.OUTCOMES``
  ``yaw``        (Y,) float64       the yaws tried (rad)
  ``scene_yaml`` () str             the bed (``Scene.to_dict`` as YAML)
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml

from ..config import Config, ConfigError
from ..hand import FINGER_JOINT_Z_M, TCP_OFFSET_M
from ..scene import Scene, generate_bed, scene_from_dict
from .grasp import Grasp, frame_from_approach
from .trial import GraspTrialSim

OPENINGS = ("full", "cap")
MUSHROOM_MIN_HEIGHT_M = 0.012   # cloud points this far above the casing count as mushroom points
TCP_FROM_FINGER_BASE_M = TCP_OFFSET_M - FINGER_JOINT_Z_M


@dataclass(frozen=True)
class DataRecipe:
    """How a grasp data set is made (stored in ``meta.json``)."""

    scenes: int = 200
    max_mushrooms: int = 10
    single_fraction: float = 0.25
    points: int = 32              # surface points per scene
    yaws: int = 6                 # rotations tried per point
    mushroom_fraction: float = 0.8
    depth_eps: float = 0.1        # VGN's eps: depth ~ U(-eps L, (1 + eps) L)
    views: int = 6
    local_trials: bool = True     # close and lift with only the mushrooms near the grasp (trial.py)
    trial_dt_s: float = 0.002     # the trials' physics step (s): agrees with 1 ms on 99.5% of trials
    opening: str = "full"         # full: the hand fully open (VGN); cap: the nearest cap plus 1 cm

    def check(self) -> None:
        for name in ("scenes", "max_mushrooms", "points", "yaws", "views"):
            if getattr(self, name) < 1:
                raise ConfigError(f"grasp-data: --{name.replace('_', '-')} = {getattr(self, name)}: must be >= 1")
        for name in ("single_fraction", "mushroom_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"grasp-data: {name} = {getattr(self, name)}: must be in [0, 1]")
        if self.opening not in OPENINGS:
            raise ConfigError(f"grasp-data: --opening = {self.opening!r}: must be one of {', '.join(OPENINGS)}")


def scene_path(root: Path, k: int) -> Path:
    return root / f"scene_{k:05d}.npz"


def make_scene(recipe: DataRecipe, rng: np.random.Generator) -> Scene:
    """A generated bed: a single mushroom with probability ``single_fraction``, else 2..max."""
    n = 1 if rng.random() < recipe.single_fraction or recipe.max_mushrooms < 2 else \
        int(rng.integers(2, recipe.max_mushrooms + 1))
    bed_seed = int(rng.integers(2**31))
    while True:
        try:
            return generate_bed(n, seed=bed_seed)
        except ConfigError:
            n -= 1   # the generator could not fit them all: fewer


def sample_points(points: np.ndarray, normals: np.ndarray, casing_z: float, count: int, mushroom_fraction: float,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``count`` surface points with normals pointing up (VGN: n_z > -0.1), ``mushroom_fraction``
    of them drawn from the points above the casing."""
    up = normals[:, 2] > -0.1
    high = up & (points[:, 2] > casing_z + MUSHROOM_MIN_HEIGHT_M)
    pools = [np.flatnonzero(high), np.flatnonzero(up)]
    idx = []
    for _ in range(count):
        pool = pools[0] if (len(pools[0]) and rng.random() < mushroom_fraction) else pools[1]
        if len(pool) == 0:
            break
        idx.append(int(pool[rng.integers(len(pool))]))
    idx_arr = np.asarray(idx, dtype=int)
    return points[idx_arr], normals[idx_arr]


def trial_opening_m(scene: Scene, point: np.ndarray, opening: str, cfg: Config) -> float:
    """How far the hand opens for the trials at surface ``point``: fully (``full``), or as the
    harvest opens it on the mushroom whose cap centre lies nearest in the top view (``cap``)."""
    if opening == "full" or not scene.mushrooms:
        return cfg.gripper.max_opening_m
    from ..task import grasp_opening_m

    nearest = min(scene.mushrooms, key=lambda m: float(np.linalg.norm(m.cap_base_centre[:2] - point[:2])))
    return float(min(grasp_opening_m(nearest), cfg.gripper.max_opening_m))


def widest_run_middle(success: np.ndarray) -> int | None:
    """Index of the middle of the longest circular run of True (None when there is none)."""
    n = len(success)
    if not success.any():
        return None
    if success.all():
        return n // 2
    start = int(np.flatnonzero(~success)[0]) + 1   # begin right after a failure: runs do not wrap
    rolled = np.roll(success, -start)
    best_len, best_mid, i = 0, 0, 0
    while i < n:
        if rolled[i]:
            j = i
            while j < n and rolled[j]:
                j += 1
            if j - i > best_len:
                best_len, best_mid = j - i, (i + j - 1) // 2
            i = j
        else:
            i += 1
    return (best_mid + start) % n


def label_scene(k: int, recipe: DataRecipe, seed: int, cfg: Config) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Make, scan and label scene ``k``: its arrays (the file's contents) and timings and counts.
    Pure in ``(k, recipe, seed, cfg)``: any process or cluster node makes the same arrays."""
    from ..threads import open3d_threads

    with open3d_threads(1):   # one CPU per scene task, and the same scan every time (threads.py)
        return _label_scene(k, recipe, seed, cfg)


def _label_scene(k: int, recipe: DataRecipe, seed: int, cfg: Config) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    from ..perception.perceive import scan_scene

    ss = np.random.SeedSequence([seed, k])
    rng = np.random.default_rng(ss)
    scene = make_scene(recipe, rng)
    t0 = time.perf_counter()
    result = scan_scene(scene, cfg.perception, seed=int(rng.integers(2**31)), views=recipe.views)
    t_scan = time.perf_counter() - t0
    fusion = result.fusion
    pts, nrm = sample_points(fusion.points, fusion.normals, scene.bed.casing_height, recipe.points,
                             recipe.mushroom_fraction, rng)
    finger = cfg.gripper.finger_length_m
    yaws = np.arange(recipe.yaws) * np.pi / recipe.yaws
    positions, quats, widths, labels, outcomes = [], [], [], [], []
    t1 = time.perf_counter()
    with GraspTrialSim(scene, cfg, local=recipe.local_trials, physics_dt_s=recipe.trial_dt_s) as trials:
        for p, n in zip(pts, nrm, strict=True):
            depth = rng.uniform(-recipe.depth_eps * finger, (1.0 + recipe.depth_eps) * finger)
            tcp = p - n * (depth - (finger - TCP_FROM_FINGER_BASE_M))
            frames = [frame_from_approach(-n, yaw) for yaw in yaws]
            opening = trial_opening_m(scene, p, recipe.opening, cfg)
            res = [trials.run(Grasp(tcp, f.as_quat(), opening, 1.0)) for f in frames]
            ok = np.array([r.success for r in res])
            best = widest_run_middle(ok)
            choice = 0 if best is None else best
            positions.append(tcp)
            quats.append(frames[choice].as_quat())
            widths.append(res[choice].width_m if best is not None else 0.0)
            labels.append(int(best is not None))
            outcomes.append([r.code for r in res])
    t_trials = time.perf_counter() - t1
    arrays = {
        "grid": fusion.vgn.grid.astype(np.float32), "origin": np.asarray(fusion.vgn.origin, dtype=float),
        "voxel_m": np.float64(fusion.vgn.voxel_m),
        "position": np.asarray(positions, dtype=float).reshape(-1, 3),
        "orientation": np.asarray(quats, dtype=float).reshape(-1, 4),
        "width": np.asarray(widths, dtype=float), "label": np.asarray(labels, dtype=np.int8),
        "trial_outcome": np.asarray(outcomes, dtype=np.int8).reshape(-1, recipe.yaws), "yaw": yaws,
        "scene_yaml": np.array(yaml.safe_dump(scene.to_dict(), sort_keys=False)),
    }
    stats = {"scene": k, "scan_s": t_scan, "trials_s": t_trials, "points": len(labels),
             "trials": len(labels) * recipe.yaws, "positives": int(np.sum(labels)), "mushrooms": len(scene.mushrooms)}
    return arrays, stats


def write_scene(root: Path, k: int, arrays: dict[str, np.ndarray]) -> Path:
    """Write scene ``k`` atomically (a temporary file renamed: an interrupted run leaves no half file)."""
    tmp = root / f".scene_{k:05d}.{os.getpid()}.tmp.npz"
    np.savez_compressed(tmp, **arrays)
    path = scene_path(root, k)
    os.replace(tmp, path)
    return path


def generate(root: str | Path, recipe: DataRecipe, seed: int = 0, workers: int = 1, cfg: Config | None = None,
             progress: Callable[[str], None] | None = None, ray: str | None = None) -> dict[str, object]:
    """Generate (or resume) a data set in ``root``: the scenes not yet on disk, one task per scene
    (``parallel.run_tasks``: ``workers`` local processes, or Ray with ``ray`` = auto, local or a
    cluster's address). Each task returns its scene's arrays and this process writes the file, so
    a cluster run writes the same files as a local one. A ``meta.json`` from a different recipe
    or seed is refused."""
    from ..parallel import check_ray, run_tasks

    recipe.check()
    check_ray(ray)
    cfg = cfg or Config()
    out = Path(root)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"format": "mushroom-harvest grasp data v1", "recipe": asdict(recipe), "seed": seed}
    meta_path = out / "meta.json"
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        old_recipe = {**asdict(DataRecipe()), "opening": "full", **old.get("recipe", {})}   # older files: VGN's
        same = {k: v for k, v in old_recipe.items() if k != "scenes"} == \
            {k: v for k, v in meta["recipe"].items() if k != "scenes"} and old.get("seed") == seed
        if not same:
            raise ConfigError(f"{meta_path}: made with another recipe or seed ({old.get('recipe')}, seed "
                              f"{old.get('seed')}); use a new --out or the same settings to resume")
    meta_path.write_text(json.dumps(meta, indent=2))
    todo = [k for k in range(recipe.scenes) if not scene_path(out, k).exists()]
    t0 = time.perf_counter()
    done = trials = 0
    for _, (arrays, s) in run_tasks(label_scene, [(k, recipe, seed, cfg) for k in todo], workers=workers, ray=ray):
        write_scene(out, int(s["scene"]), arrays)
        done += 1
        trials += int(s["trials"])
        if progress:
            wall = time.perf_counter() - t0
            eta = wall / done * (len(todo) - done)
            progress(f"scene {int(s['scene'])}: {int(s['mushrooms'])} mushrooms, {int(s['positives'])}/"
                     f"{int(s['points'])} points positive, scan {s['scan_s']:.1f} s, trials "
                     f"{s['trials_s']:.1f} s ({done}/{len(todo)}, {trials / wall:.1f} trials/s, "
                     f"{wall:.0f} s, ~{eta / 60:.0f} min left)")
    return {"generated": done, "skipped": recipe.scenes - len(todo), "trials": trials,
            "wall_s": time.perf_counter() - t0}


@dataclass
class GraspData:
    """A loaded data set: per scene its grid and labelled grasps."""

    grids: np.ndarray          # (S, R, R, R) float32
    origins: np.ndarray        # (S, 3)
    voxel_m: float
    position: list[np.ndarray]
    orientation: list[np.ndarray]
    width: list[np.ndarray]
    label: list[np.ndarray]
    scenes: list[int]
    casing_z: np.ndarray | None = None   # (S,) casing height of each bed (m); None: 0
    equivalent: list[np.ndarray] | None = None   # per scene (P, Y, 4): each point's grasp at every yaw
    succeeded: list[np.ndarray] | None = None    # per scene (P, Y) bool: which of those yaws succeeded

    def __len__(self) -> int:
        return len(self.scenes)


def load(root: str | Path) -> GraspData:
    """Every scene file of a data set (ConfigError when there is none or one is unreadable)."""
    out = Path(root)
    files = sorted(out.glob("scene_*.npz"))
    if not files:
        raise ConfigError(f"{out}: no scene_*.npz grasp data (make it with `mushroom-harvest grasp-data`)")
    grids, origins, pos, ori, wid, lab, ids, casing = [], [], [], [], [], [], [], []
    equivalent, succeeded = [], []
    voxel = None
    for f in files:
        try:
            with np.load(f, allow_pickle=False) as z:
                grids.append(z["grid"].astype(np.float32))
                origins.append(z["origin"])
                voxel = float(z["voxel_m"])
                pos.append(z["position"])
                ori.append(z["orientation"])
                wid.append(z["width"])
                lab.append(z["label"].astype(np.float32))
                bed = yaml.safe_load(str(z["scene_yaml"])).get("bed", {}) if "scene_yaml" in z else {}
                casing.append(float(bed.get("casing_height", 0.0)))
                if "trial_outcome" in z and "yaw" in z:
                    eq, ok = yaw_equivalents(z["orientation"], z["trial_outcome"], z["yaw"])
                else:   # a file without every yaw's outcome: the label is the only answer
                    eq, ok = z["orientation"][:, None, :], z["label"][:, None] > 0
                equivalent.append(eq)
                succeeded.append(ok)
        except (OSError, KeyError, ValueError, AttributeError, yaml.YAMLError) as exc:
            raise ConfigError(f"{f}: not a grasp data scene file ({exc})") from exc
        ids.append(int(f.stem.split("_")[1]))
    return GraspData(np.stack(grids), np.stack(origins), float(voxel), pos, ori, wid, lab, ids, np.asarray(casing),
                     equivalent, succeeded)


def yaw_equivalents(orientation: np.ndarray, outcome: np.ndarray, yaws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every point's grasp at each yaw tried, ``(P, Y, 4)``, and which succeeded, ``(P, Y)``.

    A point's trials share the approach and differ by the yaw about it (``frame_from_approach``
    ends in ``Rz(yaw)``), and the stored orientation is the yaw that ``widest_run_middle`` chose
    (yaw 0 for a failure), so yaw ``j``'s frame is ``stored * Rz(yaw_j - yaw_chosen)``. A button
    cap is round: on a single cap every yaw of a top-down grasp succeeds, and these are the
    equivalent answers the symmetric loss (``train.py``) accepts.
    """
    from scipy.spatial.transform import Rotation

    ok = outcome == 0   # trial.OUTCOMES[0] == "success"
    p, y = ok.shape
    if p == 0:
        return np.zeros((0, y, 4)), ok
    chosen = np.array([widest_run_middle(row) or 0 for row in ok])
    delta = yaws[None, :] - yaws[chosen][:, None]                      # (P, Y)
    base = Rotation.from_quat(np.repeat(orientation, y, axis=0))
    turn = Rotation.from_euler("z", delta.reshape(-1, 1))
    return (base * turn).as_quat().reshape(p, y, 4), ok


def scene_of(path: str | Path) -> Scene:
    """The bed a scene file was made on."""
    with np.load(path, allow_pickle=False) as z:
        return scene_from_dict(yaml.safe_load(str(z["scene_yaml"])), where=str(path))
