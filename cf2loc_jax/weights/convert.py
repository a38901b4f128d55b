"""Checkpoint import: ``python -m cf2loc_jax.convert official --stage1 CKPT --official-config YAML
[--refiner REF.ckpt [--refiner-config REF.yaml]] --out DIR``.

Turns a released official stage-1 Lightning checkpoint (``PoseQueryDiffusionLocalizer``, a
``torch.save`` zip read by :mod:`cf2loc_jax.weights.torch_checkpoint`: no PyTorch needed) into a run
directory that ``evaluate`` and ``localize`` accept (``config.json`` + ``checkpoints/best/0``).

- The experiment config is :func:`cf2loc_jax.models.experiment.stage1_base` with the official YAML's
  values mapped by :data:`RULES` (one row per official key). The checkpoint's own config (its
  ``hyper_parameters`` header) must agree with the YAML on every model field and on the
  floorplan input (``checked`` rows); a key absent from either means the official default (a
  missing ``diffusion_coordinate_convention`` is ``legacy_normalized_v0``). ``--prefer-header``
  takes the header's values where they disagree.
- Weights go through :func:`cf2loc_jax.weights.keys.convert_stage1` (strict both ways). The four
  diffusion-schedule buffers must equal :func:`cf2loc_jax.models.diffusion.cosine_schedule` within
  :data:`SCHEDULE_TOL` (our sampler recomputes the schedule; it does not read them).
- The stage-1 checkpoint carries its own copy of the DA-V2 backbone, which the official code
  uses. ``--dav2 depth_anything_v2_vits.pth`` supplies the backbone for a checkpoint without
  one; replacing a present backbone needs ``--dav2-overrides``.
- ``--refiner REF.ckpt`` (an official ``PoseLocalRefinerLightning`` checkpoint, every key under
  ``refiner.``) adds stage 2: its config comes from ``--refiner-config`` (the official
  ``PoseLocalRefiner_*.yaml``) or, without it, from the checkpoint's ``hyper_parameters``;
  its weights go through :func:`cf2loc_jax.weights.keys.convert_refiner` (the keys the dense forward
  never reads are listed in ``meta.json``). The refiner carries a copy of the stage-1 image
  branch: when it equals stage 1's (as the official training leaves it, frozen) both stages
  share one image encoding; otherwise the refiner keeps and runs its own copy, as the official
  evaluation does. ``DIR`` is then the refiner run and ``DIR/stage1`` the stage-1 run.
- The run directory is written into ``DIR.tmp-XXXX`` and renamed when complete; an existing
  non-empty ``DIR`` is replaced only with ``--overwrite``.
"""

from __future__ import annotations

import dataclasses
import os
import secrets
import shutil
import sys
from typing import Any, Callable, Mapping

import ml_collections
import numpy as np
import yaml

from cf2loc_jax.core import validate
from cf2loc_jax.models import diffusion, experiment
from cf2loc_jax.weights import checkpoints, keys as weights, torch_checkpoint
from cf2loc_jax.data import camera as camera_record
from cf2loc_jax.data.layouts import Layout, get_layout
from cf2loc_jax.models.encoders.vit import ViTConfig
from cf2loc_jax.core.errors import ArgumentParser, InputError, cli
from cf2loc_jax.core.files import sha256_file
from cf2loc_jax.models.stage1 import Stage1Config

SCHEDULE_TOL = 1e-5  # max |checkpoint buffer - recomputed cosine schedule| accepted
SCHEDULE_NAMES = {  # official buffer -> diffusion.Schedule field
    "betas": "betas",
    "alpha_cumprod": "alphas_cumprod",
    "sqrt_alpha_cumprod": "sqrt_alphas_cumprod",
    "sqrt_one_minus_alpha_cumprod": "sqrt_one_minus_alphas_cumprod",
}

# --------------------------------------------------------------------------- the mapping table

REQUIRED = "<required>"  # Rule.default: the official code cannot run without the key either
KEEP = "<keep>"  # Rule.default: an absent key leaves stage1_base()'s value (= the official default)

MODEL, VALUE, LAYOUT, UNUSED = "model", "value", "layout", "unused"


@dataclasses.dataclass(frozen=True)
class Rule:
    """What one official config key (dotted path, ``datasets.x`` for the dataset section) becomes.

    ``MODEL``: the :class:`Stage1Config` field ``ours[0]`` (``model.<field>``), read through
    :meth:`Stage1Config.from_official`. ``VALUE``: ``fn(value, official)`` sets ``ours`` (a
    tuple of values for several keys). ``LAYOUT``: a dataset-format key that our layouts fix;
    ``fn(value, layout)`` says whether it agrees with the attributes ``ours`` of our
    :class:`Layout` (a disagreement is a warning). ``UNUSED``: no effect on a converted model
    (``note`` says why). ``default`` is used when the key is absent: :data:`REQUIRED`,
    :data:`KEEP` or the official code's default. ``checked``: the YAML and the checkpoint
    header must agree (every ``MODEL`` rule is checked).
    """

    official: str
    kind: str
    ours: tuple[str, ...] = ()
    fn: Callable[[Any, Any], Any] | None = None
    default: Any = KEEP
    checked: bool = False
    note: str = ""

    @property
    def compared(self) -> bool:
        return self.checked or self.kind == MODEL


def _cast(cast: type) -> Callable[[Any, Any], Any]:
    return lambda value, _: cast(value)


def _choice(table: Mapping[str, str], what: str) -> Callable[[Any, Any], str]:
    def pick(value, _):
        if str(value).lower() not in table:
            raise ValueError(f"unsupported {what} {value!r}; expected one of {', '.join(table)}")
        return table[str(value).lower()]

    return pick


def _floorplan_size(value, _) -> tuple[int, int]:
    """Official ``floorplan_img_size`` is PIL's ``(W, H)``; ours is ``(H, W)``."""
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ValueError(f"must be [W, H], got {value!r}")
    return int(value[1]), int(value[0])


def _split_file(value, official) -> str:
    """``""`` (= ROOT/split.yaml, so ``evaluate --root`` finds it) when that is where it points."""
    root = _lookup(official, "datasets.data_folder")[1]
    if root is not None and os.path.normpath(str(value)) == os.path.normpath(os.path.join(str(root), "split.yaml")):
        return ""
    return str(value)


def _rot90(value, _) -> tuple[float, tuple[int, ...]]:
    """Official ``map_pose_rot_aug {enable, p, angles}`` -> ``(rot90_p, rot90_ks)``."""
    if not isinstance(value, Mapping):
        raise ValueError(f"must be a mapping, got {value!r}")
    angles = [int(a) % 360 for a in value.get("angles", [0, 90, 180, 270])]
    if any(a % 90 for a in angles):
        raise ValueError("angles must be multiples of 90 degrees")
    p = float(value.get("p", 0.0)) if value.get("enable", False) else 0.0
    return p, tuple(a // 90 for a in angles) or (0,)


LAYOUT_TYPES = {"s3d": "s3d", "structured3d": "s3d", "zind": "zind", "semrayloc": "semrayloc",
                "clear_semrayloc": "semrayloc", "gibson": "gibson"}
REPRESENTATIONS = {"rgb": "gray", "semantic_onehot": "onehot"}


def _same(attr: str) -> Callable[[Any, Layout], bool]:
    return lambda value, layout: value == getattr(layout, attr)


RULES: tuple[Rule, ...] = (
    # model (Stage1Config.from_official)
    Rule("image_encoder", MODEL, ("model.image_backbone",)),
    Rule("freeze_image_backbone", MODEL, ("model.freeze_image_backbone",)),
    Rule("image_token_grid", MODEL, ("model.image_token_grid",)),
    Rule("diffusion_feature_dim", MODEL, ("model.feature_dim",)),
    Rule("diffusion_num_heads", MODEL, ("model.num_heads",)),
    Rule("diffusion_dropout", MODEL, ("model.dropout",)),
    Rule("diffusion_image_layers", MODEL, ("model.image_layers",)),
    Rule("diffusion_map_input_mode", MODEL, ("model.map_input_mode",), default=REQUIRED),
    Rule("diffusion_map_feature_dim", MODEL, ("model.map_feature_dim",)),
    Rule("diffusion_map_context_blocks", MODEL, ("model.map_context_blocks",)),
    Rule("diffusion_denoiser_layers", MODEL, ("model.denoiser_layers",)),
    Rule("diffusion_pose_fourier_bands", MODEL, ("model.pose_fourier_bands",)),
    Rule("diffusion_coordinate_convention", MODEL, ("model.coordinate_convention",)),
    Rule("diffusion_metric_relative_max_m", MODEL, ("model.metric_relative_max_m",)),
    Rule("diffusion_metric_relative_scale_m", MODEL, ("model.metric_relative_scale_m",)),
    # input pipeline
    Rule("datasets.floorplan_img_size", VALUE, ("data.floorplan_size",), _floorplan_size, default=REQUIRED,
         checked=True),
    Rule("datasets.floorplan_representation", VALUE, ("data.floorplan_representation",),
         _choice(REPRESENTATIONS, "floorplan_representation"), default="rgb", checked=True),
    Rule("datasets.map_pose_rot_aug", VALUE, ("data.rot90_p", "data.rot90_ks"), _rot90, default={}),
    Rule("batch_size", VALUE, ("data.batch_size",), _cast(int), default=REQUIRED),
    Rule("seed", VALUE, ("seed",), _cast(int)),
    # dataset
    Rule("datasets.dataset_type", VALUE, ("dataset.layout",), _choice(LAYOUT_TYPES, "dataset_type"),
         default=REQUIRED),
    Rule("datasets.map_res", VALUE, ("dataset.resolution",), _cast(float)),
    Rule("datasets.data_folder", VALUE, ("dataset.root",), _cast(str), default=REQUIRED),
    Rule("datasets.data_splits", VALUE, ("dataset.split_file",), _split_file, default=REQUIRED),
    Rule("datasets.val_split", VALUE, ("dataset.val_split",), _cast(str)),
    Rule("datasets.val_subset_fraction", VALUE, ("dataset.val_subset_fraction",), _cast(float)),
    Rule("datasets.val_subset_seed", VALUE, ("dataset.val_subset_seed",), _cast(int)),
    # diffusion and modes
    Rule("diffusion_train_steps", VALUE, ("diffusion.train_steps",), _cast(int)),
    Rule("diffusion_train_particles", VALUE, ("diffusion.train_particles",), _cast(int)),
    Rule("diffusion_val_particles", VALUE, ("diffusion.sample_particles",), _cast(int)),
    Rule("diffusion_sample_steps", VALUE, ("diffusion.sample_steps",), _cast(int)),
    Rule("diffusion_theta_loss_weight", VALUE, ("diffusion.theta_loss_weight",), _cast(float)),
    Rule("diffusion_mode_sigma_m", VALUE, ("modes.sigma_m",), _cast(float)),
    Rule("diffusion_mode_sigma_deg", VALUE, ("modes.sigma_deg",), _cast(float)),
    # optimisation
    Rule("lr", VALUE, ("optim.lr",), _cast(float)),
    Rule("min_lr", VALUE, ("optim.min_lr",), _cast(float)),
    Rule("weight_decay", VALUE, ("optim.weight_decay",), _cast(float)),
    Rule("gradient_clip_val", VALUE, ("optim.grad_clip",), _cast(float)),
    Rule("epochs", VALUE, ("train.epochs",), _cast(int)),
    Rule("val_batch_size", VALUE, ("train.val_batch_size",), _cast(int)),
    # dataset-format keys our layouts fix (official DisCoDataset._scene_format)
    Rule("datasets.pose_file", LAYOUT, ("pose_file",), _same("pose_file")),
    Rule("datasets.rgb_dir", LAYOUT, ("rgb_dir",), _same("rgb_dir")),
    Rule("datasets.depth_file", LAYOUT, ("depth_file",), _same("depth_file")),
    Rule("datasets.map_file", LAYOUT, ("map_file", "semantic_map_file"),
         lambda v, lay: v in (lay.map_file, lay.semantic_map_file)),
    Rule("datasets.pose_in_meters", LAYOUT, ("pose_in_metres",), lambda v, lay: bool(v) == lay.pose_in_metres),
    Rule("datasets.pose_meter_origin", LAYOUT, ("origin",),
         lambda v, lay: not lay.pose_in_metres or v == lay.origin),
    Rule("datasets.pose_theta_sign", LAYOUT, ("theta_sign",), lambda v, lay: float(v) == lay.theta_sign),
    Rule("datasets.pose_theta_offset", LAYOUT, (), lambda v, _: float(v) == 0.0, note="no theta offset here"),
    Rule("datasets.map_data_folder", LAYOUT, (), lambda v, _: False,
         note="maps are read from each scene folder here"),
    # no effect on a converted model
    *(Rule(k, UNUSED, note="training infrastructure") for k in (
        "project_name", "run_name", "use_wandb", "gpu_ids", "num_workers", "log_every_n_steps", "precision",
        "num_sanity_val_steps")),
    Rule("dptv2_ckpt_path", UNUSED, note="the stage-1 checkpoint carries the backbone (see --dav2)"),
    Rule("diffusion_map_pretrained", UNUSED, note="initialisation of the map ResNet, replaced by the weights"),
    Rule("datasets.local_map_crop_size_meters", UNUSED, note="stage-2 crops"),
    Rule("datasets.hard_negative", UNUSED, note="training-time sampling"),
    Rule("datasets.pose_aug", UNUSED, note="training-time augmentation"),
)

# --------------------------------------------------------------------------- official config -> ours


def _lookup(cfg: Mapping, dotted: str) -> tuple[bool, Any]:
    node: Any = cfg
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return False, None
        node = node[part]
    return True, node


def _leaves(cfg: Mapping, prefix: str = "") -> list[str]:
    out = []
    for k, v in cfg.items():
        out += _leaves(v, f"{prefix}{k}.") if isinstance(v, Mapping) and v else [f"{prefix}{k}"]
    return out


def unknown_keys(official: Mapping) -> list[str]:
    """Official config keys no rule covers (a rule covers its key and everything below it)."""
    known = tuple(r.official for r in RULES)
    return sorted(k for k in _leaves(official) if not any(k == r or k.startswith(r + ".") for r in known))


def official_values(official: Mapping, source: str, vit: ViTConfig, only_compared: bool = False) -> dict[str, Any]:
    """``{our dotted key: value}`` for the MODEL and VALUE rules of one official config."""
    rules = [r for r in RULES if r.compared or not only_compared]
    for rule in rules:
        if rule.default == REQUIRED and not _lookup(official, rule.official)[0]:
            raise InputError(f"official config lacks {rule.official}", source)
    try:
        model = Stage1Config.from_official(official, vit=vit)
    except (ValueError, TypeError) as e:
        raise InputError(f"official config: {e}", source)
    out: dict[str, Any] = {}
    for rule in rules:
        if rule.kind == MODEL:
            out[rule.ours[0]] = getattr(model, rule.ours[0].split(".", 1)[1])
        elif rule.kind == VALUE:
            found, value = _lookup(official, rule.official)
            if not found:
                if rule.default == KEEP:
                    continue
                value = rule.default
            try:
                converted = rule.fn(value, official)
            except (ValueError, TypeError) as e:
                raise InputError(f"official config {rule.official}: {e}", source)
            values = converted if len(rule.ours) > 1 else (converted,)
            out.update(zip(rule.ours, values))
    return out


def layout_warnings(official: Mapping, layout_name: str) -> list[str]:
    """One line per dataset-format key that our layout reads differently."""
    layout = get_layout(layout_name)
    out = []
    for rule in RULES:
        found, value = _lookup(official, rule.official)
        if rule.kind == LAYOUT and found and not rule.fn(value, layout):
            ours = ", ".join(f"{a}={getattr(layout, a)!r}" for a in rule.ours)
            out.append(f"{rule.official}={value!r} is not what layout {layout_name!r} reads"
                       + (f" ({ours})" if ours else "") + (f": {rule.note}" if rule.note else ""))
    return out


@dataclasses.dataclass
class DerivedConfig:
    config: ml_collections.ConfigDict
    differences: list[str]  # "key: YAML x, header y" resolved in favour of the header (--prefer-header)
    warnings: list[str]
    unused: list[str]  # official keys with no effect here
    unknown: list[str]  # official keys no rule knows


def derive_config(yaml_cfg: Mapping, header: Mapping | None, yaml_path: str, ckpt_path: str,
                  prefer_header: bool = False, vit: ViTConfig = ViTConfig()) -> DerivedConfig:
    """Our experiment config from the official YAML, checked against the checkpoint's header."""
    values = official_values(yaml_cfg, yaml_path, vit)
    differences = []
    if header is not None:
        theirs = official_values(header, f"{ckpt_path} (hyper_parameters)", vit, only_compared=True)
        for rule in RULES:
            for key in rule.ours if rule.compared else ():
                if key in theirs and values.get(key) != theirs[key]:
                    differences.append(f"{rule.official} (config.{key}): YAML {values.get(key)!r}, "
                                       f"checkpoint {theirs[key]!r}")
        if differences and not prefer_header:
            raise InputError("the official config and the checkpoint's hyper_parameters disagree on "
                             + "; ".join(differences) + " (pass --prefer-header to use the checkpoint's)", yaml_path)
        values.update(theirs)
    config = experiment.stage1_base()
    for key, value in values.items():
        section, _, leaf = key.rpartition(".")
        node = config[section] if section else config
        node[leaf] = list(value) if isinstance(value, tuple) else value
    for f in dataclasses.fields(vit):
        config.model.vit[f.name] = getattr(vit, f.name)
    config.model.dav2_checkpoint = ""  # the weights are in the run directory
    experiment.model_config(config)  # validates the section (one line per problem)
    experiment.data_config(config)
    onehot = config.data.floorplan_representation == "onehot"
    if onehot != (config.model.map_input_mode == "semantic_onehot"):
        raise InputError(f"floorplan_representation {config.data.floorplan_representation!r} does not fit "
                         f"diffusion_map_input_mode {config.model.map_input_mode!r}", yaml_path)
    unused = sorted(r.official for r in RULES if r.kind == UNUSED and _lookup(yaml_cfg, r.official)[0])
    return DerivedConfig(config, differences, layout_warnings(yaml_cfg, config.dataset.layout), unused,
                         unknown_keys(yaml_cfg))


def read_official_yaml(path: str, stage: int = 1) -> dict:
    if not os.path.isfile(path):
        raise InputError("no such file", path)
    try:
        with open(path, encoding="utf-8") as f:
            cfg = yaml.safe_load(f)
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise InputError(f"not a readable YAML file: {str(e).splitlines()[0]}", path)
    if not isinstance(cfg, dict):
        raise InputError("an official config must be a YAML mapping", path)
    refiner = sorted(k for k in cfg if str(k).startswith("refiner_"))
    if refiner and stage == 1:
        raise InputError(f"this is a refiner (stage-2) config ({refiner[0]}, ...); pass the stage-1 "
                         "PoseQueryDiffusion_*.yaml (and this one as --refiner-config)", path)
    if not refiner and stage == 2:
        raise InputError("no refiner_* keys: not a refiner (PoseLocalRefiner_*.yaml) config", path)
    return cfg


# --------------------------------------------------------------------------- checkpoint reading


@dataclasses.dataclass
class OfficialCheckpoint:
    path: str
    state_dict: dict[str, np.ndarray]
    header: dict | None  # the flat official config the checkpoint was trained with
    epoch: int | None
    global_step: int | None


def read_stage1_checkpoint(path: str) -> OfficialCheckpoint:
    """An official stage-1 Lightning checkpoint; refuses refiner and DA-V2 files with one line."""
    obj = torch_checkpoint.load(path)
    if not isinstance(obj, dict) or "state_dict" not in obj:
        keys = list(obj) if isinstance(obj, dict) else []
        if keys and all(isinstance(k, str) and k.startswith(("pretrained.", "depth_head.")) for k in keys):
            raise InputError("this is a Depth Anything V2 weights file, not a stage-1 checkpoint (pass it as --dav2)",
                             path)
        raise InputError("no state_dict: not a Lightning checkpoint", path)
    state_dict = torch_checkpoint.flat_state_dict(obj, path)
    if state_dict and all(k.startswith("refiner.") for k in state_dict):
        raise InputError("this is a stage-2 refiner checkpoint (every key under refiner.); "
                         "convert the stage-1 (PoseQueryDiffusion) checkpoint", path)
    header = obj.get("hyper_parameters")
    if isinstance(header, dict) and set(header) == {"config"} and isinstance(header["config"], dict):
        header = header["config"]  # the refiner's layout (hparams_name=None), tolerated
    if not isinstance(header, dict) or not header:
        header = None
    as_int = lambda v: int(v) if isinstance(v, int) else None  # noqa: E731
    return OfficialCheckpoint(path, state_dict, header, as_int(obj.get("epoch")), as_int(obj.get("global_step")))


def schedule_max_diff(buffers: Mapping[str, np.ndarray], num_steps: int, cosine_s: float, path: str) -> float:
    """Max |checkpoint schedule buffer - :func:`diffusion.cosine_schedule`| over the four buffers."""
    ours = diffusion.cosine_schedule(num_steps, cosine_s)._asdict()
    worst = 0.0
    for name, field in SCHEDULE_NAMES.items():
        theirs = np.asarray(buffers[name], np.float64)
        if theirs.shape != (num_steps,):
            raise InputError(f"schedule buffer {name} has shape {theirs.shape}; diffusion_train_steps is {num_steps}",
                             path)
        worst = max(worst, float(np.max(np.abs(theirs - np.asarray(ours[field], np.float64)))))
    return worst


def _has_backbone(state_dict: Mapping) -> bool:
    return any(k.startswith(weights.STAGE1_BACKBONE) for k in state_dict)


def _convert_without_backbone(state_dict: Mapping, config: Stage1Config) -> weights.Converted:
    """:func:`weights.convert_stage1` for a checkpoint that lacks the image backbone."""
    entries = [e for e in weights.stage1_entries(config) if not e.key.startswith(weights.STAGE1_BACKBONE)]
    shapes = weights.stage1_variable_shapes(config)
    image = {k: v for k, v in shapes["params"]["image_encoder"].items() if k != "backbone"}
    expected = {"params": dict(shapes["params"], image_encoder=image), "batch_stats": shapes["batch_stats"]}
    return weights.convert(state_dict, entries, expected, ignore=((), (".num_batches_tracked",)),
                           buffers=weights.SCHEDULE_BUFFERS)


def _count(tree: Any) -> int:
    if isinstance(tree, Mapping):
        return sum(_count(v) for v in tree.values())
    return int(np.size(tree))


def _max_abs_diff(a: Any, b: Any) -> float:
    if isinstance(a, Mapping):
        return max((_max_abs_diff(a[k], b[k]) for k in a), default=0.0)
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) if np.size(a) else 0.0


# --------------------------------------------------------------------------- the run directory


def _check_out(out: str, overwrite: bool) -> None:
    """--overwrite replaces a run directory (one with config.json), never another folder."""
    validate.output_dir(out, "--out", must_be_empty=True, overwrite=overwrite,
                        replaceable=lambda p: os.path.isfile(os.path.join(p, checkpoints.CONFIG_FILE)))


def _fresh_dir(prefix: str) -> str:
    """A new directory ``PREFIX<random>`` (with the usual permissions, unlike ``mkdtemp``)."""
    while True:
        path = prefix + secrets.token_hex(4)
        try:
            os.mkdir(path)
            return path
        except FileExistsError:
            continue


def _write_run(path: str, config: ml_collections.ConfigDict, variables: dict, meta: dict) -> None:
    checkpoints.write_config(path, config)
    camera_record.write_camera(path, camera_record.dataset_camera(config))  # the dataset's camera (docs/cameras.md)
    store = checkpoints.RunCheckpoints(path)
    try:
        store.save_best(0, variables, meta)
        store.wait()
    finally:
        store.close()


def write_run_dir(out: str, config: ml_collections.ConfigDict, variables: dict, meta: dict,
                  overwrite: bool = False, nested: Mapping[str, tuple] | None = None) -> None:
    """``config.json`` + ``checkpoints/best/0`` (and ``nested`` runs ``{name: (config, variables,
    meta)}`` in subfolders) built in ``OUT.tmp-XXXX``, then renamed to ``out``."""
    out = os.path.abspath(out)
    _check_out(out, overwrite)
    os.makedirs(os.path.dirname(out), exist_ok=True)
    tmp = _fresh_dir(out + ".tmp-")
    try:
        _write_run(tmp, config, variables, meta)
        for name, run in (nested or {}).items():
            _write_run(os.path.join(tmp, name), *run)
        old = None
        if os.path.isdir(out):
            old = _fresh_dir(out + ".old-")
            os.rename(out, os.path.join(old, "run"))
        try:
            os.rename(tmp, out)
        except OSError:
            if old:  # put the previous run back
                os.rename(os.path.join(old, "run"), out)
                os.rmdir(old)
            raise
        if old:
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# --------------------------------------------------------------------------- conversion


STAGE1_SUBDIR = "stage1"  # where a two-stage conversion puts the stage-1 run


def read_refiner_checkpoint(path: str) -> tuple[dict[str, np.ndarray], dict | None]:
    """``(state_dict, config)`` of an official refiner checkpoint (config from its header)."""
    obj = torch_checkpoint.load(path)
    if not isinstance(obj, dict) or "state_dict" not in obj:
        raise InputError("no state_dict: not a Lightning checkpoint", path)
    state_dict = torch_checkpoint.flat_state_dict(obj, path)
    if not state_dict or not all(k.startswith(weights.REFINER) for k in state_dict):
        raise InputError("not a refiner checkpoint (its keys are not all under refiner.); "
                         "a stage-1 checkpoint goes to --stage1", path)
    header = obj.get("hyper_parameters")
    if isinstance(header, dict) and isinstance(header.get("config"), dict):
        header = header["config"]
    return state_dict, header if isinstance(header, dict) and header else None


REFINER_IMAGE_PREFIXES = tuple(weights.REFINER + k for k in ("image_encoder.", "image_norm.", "image_mixer."))


def convert_refiner_checkpoint(path: str, state_dict: Mapping, cfg: Mapping | None, refiner_yaml: str | None,
                               stage1_config: ml_collections.ConfigDict,
                               stage1_params: Mapping) -> tuple[ml_collections.ConfigDict, dict, dict]:
    """``(config, variables, meta)`` of the refiner run for an official refiner checkpoint
    (``state_dict`` and its config ``cfg``, from ``refiner_yaml`` or the header) trained on the
    stage 1 of ``stage1_config``."""
    from cf2loc_jax.models.refiner import RefinerConfig

    source = refiner_yaml or f"{path} (hyper_parameters)"
    if cfg is None:
        raise InputError("the refiner checkpoint has no hyper_parameters: pass --refiner-config "
                         "PoseLocalRefiner_*.yaml", path)
    s1 = experiment.model_config(stage1_config)
    try:
        rcfg = RefinerConfig.from_official(cfg, image=s1)
    except ValueError as e:
        raise InputError(str(e), source)
    for key, ours in (("diffusion_map_input_mode", s1.map_input_mode),
                      ("diffusion_coordinate_convention", s1.coordinate_convention)):
        theirs = cfg.get(key, "legacy_normalized_v0" if key == "diffusion_coordinate_convention" else None)
        if theirs is not None and theirs != ours:
            raise InputError(f"the refiner was trained on a stage 1 with {key}={theirs!r}; this stage 1 has {ours!r}",
                             source)
    if rcfg.map_input_mode != s1.map_input_mode:
        raise InputError(f"refiner_map_input_mode {rcfg.map_input_mode!r} differs from the stage-1 "
                         f"{s1.map_input_mode!r}", source)
    has_copy = any(k.startswith(REFINER_IMAGE_PREFIXES) for k in state_dict)
    image_diff = None
    if has_copy:
        try:
            full = weights.convert_refiner(state_dict, dataclasses.replace(rcfg, own_image_branch=True))
        except InputError as e:
            raise InputError(e.message, path)
        image_diff = _max_abs_diff(full.params["image_encoder"], stage1_params["image_encoder"])
    own = has_copy and image_diff != 0.0
    try:
        converted = weights.convert_refiner(state_dict, dataclasses.replace(rcfg, own_image_branch=own))
    except InputError as e:
        raise InputError(e.message, path)

    config = experiment.refiner_base()
    config.stage1_run = STAGE1_SUBDIR
    config.stage1_convention = s1.coordinate_convention
    config.dataset = stage1_config.dataset
    for f in ("image_size", "image_mean", "image_std", "pad_to_multiple"):
        config.data[f] = stage1_config.data[f]
    for f in dataclasses.fields(rcfg):
        if f.name != "image":
            config.model[f.name] = getattr(rcfg, f.name)
    config.model.own_image_branch = own
    if own:
        config.model.image = stage1_config.model.copy_and_resolve_references()
        for f in experiment.WEIGHT_FIELDS:
            del config.model.image[f]
    config.data.refiner_max_delta_m = rcfg.max_delta_m
    config.data.refiner_max_delta_deg = rcfg.max_delta_deg
    config.data.refiner_score_sigma_m = float(cfg.get("refiner_score_sigma_m", 0.5))
    config.data.refiner_score_sigma_deg = float(cfg.get("refiner_score_sigma_deg", 20.0))
    config.data.refiner_eval_seed = int(cfg.get("refiner_val_seed", 42))
    config.loss.heatmap_sigma_m = float(cfg.get("refiner_dense_heatmap_sigma_m", 0.2))
    config.loss.score_weight = float(cfg.get("refiner_score_loss_weight", 0.25))
    experiment.data_config(config)  # validates
    meta = {
        "stage": 2, "converted_from": "official",
        "source": {"refiner": os.path.abspath(path), "refiner_sha256": sha256_file(path),
                   "config": os.path.abspath(refiner_yaml) if refiner_yaml else "checkpoint hyper_parameters"},
        "image_branch": ("own copy (differs from stage 1's by max |diff| %.3g)" % image_diff if own
                         else "shared with stage 1 (the refiner's copy is identical)" if has_copy
                         else "shared with stage 1 (the checkpoint has no copy)"),
        "image_branch_max_abs_diff": image_diff,
        "ignored_keys": converted.ignored,
        "stats": {"state_dict_keys": len(state_dict), "mapped_keys": len(state_dict) - len(converted.ignored),
                  "ignored_keys": len(converted.ignored), "parameters": _count(converted.params)},
    }
    return config, {"params": converted.params, "batch_stats": converted.batch_stats}, meta


def convert_official(stage1: str, official_config: str, out: str, dav2: str | None = None, overwrite: bool = False,
                     prefer_header: bool = False, dav2_overrides: bool = False,
                     vit: ViTConfig = ViTConfig(), refiner: str | None = None,
                     refiner_config: str | None = None) -> dict:
    """Convert an official stage-1 checkpoint (and with ``refiner`` its refiner) into the run
    directory ``out``; returns its ``meta`` (a two-stage run: the refiner's, with the stage-1
    meta under ``"stage1"``).

    ``vit`` is the backbone architecture (DA-V2 ViT-S for every official model; tests pass a
    tiny one).
    """
    _check_out(os.path.abspath(out), overwrite)
    yaml_cfg = read_official_yaml(official_config)
    if refiner is not None:  # read (and refuse) the stage-2 inputs before the stage-1 work
        r_state, r_header = read_refiner_checkpoint(refiner)
        r_cfg = read_official_yaml(refiner_config, stage=2) if refiner_config else r_header
    ckpt = read_stage1_checkpoint(stage1)
    derived = derive_config(yaml_cfg, ckpt.header, official_config, stage1, prefer_header, vit)
    config = derived.config
    model_cfg = experiment.model_config(config)

    has_backbone = _has_backbone(ckpt.state_dict)
    if has_backbone and dav2 and not dav2_overrides:
        raise InputError("the checkpoint carries its own image backbone, which the official code uses; "
                         "pass --dav2-overrides to replace it with --dav2", stage1)
    if not has_backbone and not dav2:
        raise InputError(f"the checkpoint has no image backbone ({weights.STAGE1_BACKBONE}*): "
                         "pass --dav2 depth_anything_v2_vits.pth", stage1)
    missing = [k for k in SCHEDULE_NAMES if k not in ckpt.state_dict]
    if missing:
        raise InputError(f"no diffusion schedule buffers ({', '.join(missing)}): not a stage-1 checkpoint", stage1)
    schedule_diff = schedule_max_diff(ckpt.state_dict, config.diffusion.train_steps, config.diffusion.cosine_s, stage1)
    if schedule_diff > SCHEDULE_TOL:
        raise InputError(f"diffusion schedule buffers differ from the cosine schedule (T="
                         f"{config.diffusion.train_steps}) by {schedule_diff:.3g} > {SCHEDULE_TOL:g}; "
                         "our sampler recomputes the schedule, so this checkpoint would not sample as trained", stage1)
    try:
        convert = weights.convert_stage1 if has_backbone else _convert_without_backbone
        converted = convert(ckpt.state_dict, model_cfg)
    except InputError as e:
        raise InputError(e.message, stage1)
    params = converted.params
    source: dict[str, Any] = {"stage1": os.path.abspath(stage1), "stage1_sha256": sha256_file(stage1),
                              "backbone": "checkpoint"}
    if dav2:
        try:
            backbone = weights.convert_dav2(torch_checkpoint.flat_state_dict(torch_checkpoint.load(dav2), dav2),
                                            model_cfg.vit)
        except InputError as e:
            raise InputError(e.message, dav2)
        if has_backbone:
            source["backbone_max_abs_diff_to_dav2"] = _max_abs_diff(params["image_encoder"]["backbone"], backbone)
        params = weights.with_backbone(params, backbone)
        source.update(dav2=os.path.abspath(dav2), dav2_sha256=sha256_file(dav2), backbone="dav2")

    mapped = len(ckpt.state_dict) - len(converted.ignored) - len(converted.buffers)
    meta = {
        "stage": 1,
        "converted_from": "official",
        "source": source,
        "official_config": {"path": os.path.abspath(official_config), "name": os.path.basename(official_config),
                            "run_name": str(yaml_cfg.get("run_name", ""))},
        "header": "checkpoint hyper_parameters" if ckpt.header is not None else "none",
        "header_differences_taken": derived.differences,
        "epoch": ckpt.epoch,
        "global_step": ckpt.global_step,
        "ignored_keys": converted.ignored,
        "unused_config_keys": derived.unused,
        "unknown_config_keys": derived.unknown,
        "warnings": derived.warnings,
        "stats": {"state_dict_keys": len(ckpt.state_dict), "mapped_keys": mapped,
                  "schedule_buffers": len(converted.buffers), "ignored_keys": len(converted.ignored),
                  "parameters": _count(params), "batch_stat_values": _count(converted.batch_stats),
                  "schedule_max_abs_diff": schedule_diff},
        "coordinate_convention": model_cfg.coordinate_convention,
        "map_input_mode": model_cfg.map_input_mode,
    }
    variables = {"params": params, "batch_stats": converted.batch_stats}
    if refiner is None:
        write_run_dir(out, config, variables, meta, overwrite)
        return meta
    r_config, r_vars, r_meta = convert_refiner_checkpoint(refiner, r_state, r_cfg, refiner_config, config, params)
    r_meta["stage1"] = meta
    write_run_dir(out, r_config, r_vars, r_meta, overwrite, nested={STAGE1_SUBDIR: (config, variables, meta)})
    return r_meta


def _backbone_line(source: dict) -> str:
    if source["backbone"] == "checkpoint":
        return "image backbone from the checkpoint"
    line = f"image backbone from --dav2 {os.path.basename(source['dav2'])}"
    if "backbone_max_abs_diff_to_dav2" in source:
        line += f" (replacing the checkpoint's; max |diff| {source['backbone_max_abs_diff_to_dav2']:.3g})"
    return line


def summary_lines(meta: dict, config_out: str) -> list[str]:
    s = meta["stats"]
    epoch = f" (epoch {meta['epoch']})" if meta["epoch"] is not None else ""
    lines = [
        f"converted {os.path.basename(meta['source']['stage1'])}{epoch} with {meta['official_config']['name']} "
        f"-> {config_out}",
        f"  keys: {s['mapped_keys']} of {s['state_dict_keys']} mapped, {s['schedule_buffers']} schedule buffers "
        f"(max |diff| to the cosine schedule {s['schedule_max_abs_diff']:.2g}), {s['ignored_keys']} set aside "
        "(never read by the official forward pass)",
        f"  parameters: {s['parameters']:,} (+ {s['batch_stat_values']:,} BatchNorm statistics); "
        + _backbone_line(meta["source"]),
        f"  convention: {meta['coordinate_convention']}; map input: {meta['map_input_mode']}",
    ]
    lines += [f"  took the checkpoint's value: {d}" for d in meta["header_differences_taken"]]
    lines += [f"  warning: {w}" for w in meta["warnings"]]
    if meta["unknown_config_keys"]:
        lines.append(f"  warning: official config keys with no meaning here: {', '.join(meta['unknown_config_keys'])}")
    if meta["header"] == "none":
        lines.append("  note: the checkpoint has no hyper_parameters; the YAML alone defined the config")
    return lines


def refiner_summary_lines(meta: dict) -> list[str]:
    s = meta["stats"]
    return [
        f"refiner {os.path.basename(meta['source']['refiner'])}: {s['mapped_keys']} of {s['state_dict_keys']} keys "
        f"mapped, {s['ignored_keys']} set aside (never read by the dense forward pass); "
        f"{s['parameters']:,} parameters",
        f"  image branch: {meta['image_branch']}",
    ]


@cli
def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    p = ArgumentParser(prog="cf2loc_jax.convert", description="Import checkpoints into cf2loc-jax run directories.")
    sub = p.add_subparsers(dest="source", required=True, metavar="{official}")
    o = sub.add_parser("official", help="an official CF2Loc stage-1 Lightning checkpoint",
                       description="Convert an official CF2Loc stage-1 Lightning checkpoint (no PyTorch needed).")
    o.add_argument("--stage1", required=True, metavar="CKPT", help="official stage-1 .ckpt (PoseQueryDiffusion)")
    o.add_argument("--official-config", required=True, metavar="YAML",
                   help="the official configs/PoseQueryDiffusion_*.yaml it was trained with")
    o.add_argument("--dav2", metavar="PTH", help="depth_anything_v2_vits.pth, for a checkpoint without a backbone")
    o.add_argument("--dav2-overrides", action="store_true",
                   help="replace the checkpoint's own backbone with --dav2")
    o.add_argument("--prefer-header", action="store_true",
                   help="where the YAML and the checkpoint's hyper_parameters disagree, use the checkpoint's")
    o.add_argument("--refiner", metavar="CKPT", help="official refiner .ckpt (PoseLocalRefiner) for stage 2")
    o.add_argument("--refiner-config", metavar="YAML",
                   help="its configs/PoseLocalRefiner_*.yaml (default: the checkpoint's hyper_parameters)")
    o.add_argument("--out", required=True, metavar="DIR", help="run directory to write")
    o.add_argument("--overwrite", action="store_true", help="replace a non-empty DIR")
    args = p.parse_args(argv)
    if args.refiner_config and not args.refiner:
        p.error("--refiner-config needs --refiner")
    meta = convert_official(args.stage1, args.official_config, args.out, args.dav2, args.overwrite,
                            args.prefer_header, args.dav2_overrides, refiner=args.refiner,
                            refiner_config=args.refiner_config)
    if args.refiner:
        print("\n".join(summary_lines(meta["stage1"], os.path.join(args.out, STAGE1_SUBDIR))))
        print("\n".join(refiner_summary_lines(meta)))
    else:
        print("\n".join(summary_lines(meta, args.out)))
    print(f"evaluate: python -m cf2loc_jax.evaluate --checkpoint {args.out} --split test "
          f"[--root DATASET_ROOT]")
