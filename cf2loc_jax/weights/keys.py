"""Official PyTorch state dicts -> this project's Flax variables, strictly.

Input is a flat ``{official key: np.ndarray}`` (how it was read from a ``.ckpt`` / ``.pth`` is
the caller's business). Every official key must either map to exactly one of our parameters or
batch statistics, or be on a short list of keys the official forward pass never reads
(BatchNorm ``num_batches_tracked``, the ViT ``mask_token``, DA-V2's depth head); every one of
our leaves must receive a key; shapes must agree after the layout change. Anything else is an
:class:`~cf2loc_jax.core.errors.InputError` that names the offending keys.

Layout changes: linear ``weight [out, in]`` -> ``kernel [in, out]``; conv ``[O, I, kh, kw]`` ->
``[kh, kw, I, O]``; 1x1 convs that we run as linear layers -> ``[I, O]``; ``in_proj_weight
[3E, E]`` -> ``in_proj_kernel [E, 3E]`` (columns q, k, v); norm ``weight`` -> ``scale``.
The stage-1 checkpoint's diffusion-schedule buffers are returned separately.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Iterable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from cf2loc_jax.core.errors import InputError
from cf2loc_jax.models.encoders.vit import DinoViT, ViTConfig
from cf2loc_jax.models.refiner import DenseRefiner, RefinerConfig
from cf2loc_jax.models.stage1 import Stage1Config, Stage1Model

SCHEDULE_BUFFERS = ("betas", "alpha_cumprod", "sqrt_alpha_cumprod", "sqrt_one_minus_alpha_cumprod")
STAGE1_BACKBONE = "condition_encoder.image_encoder.backbone."
DAV2_BACKBONE = "pretrained."

Path = tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class Entry:
    """One official tensor and where it goes: ``collection`` / ``path``, after ``layout``."""

    key: str
    collection: str  # "params" | "batch_stats"
    path: Path
    layout: str  # "copy" | "linear" | "conv" | "conv1x1"


_LAYOUTS = {
    "copy": lambda w: w,
    "linear": lambda w: w.T,
    "conv": lambda w: w.transpose(2, 3, 1, 0),
    "conv1x1": lambda w: w[:, :, 0, 0].T,
}


def _p(key: str, path: Path, layout: str = "copy") -> Entry:
    return Entry(key, "params", path, layout)


def _linear(key: str, path: Path, bias: bool = True, layout: str = "linear") -> list[Entry]:
    out = [_p(f"{key}.weight", path + ("kernel",), layout)]
    if bias:
        out.append(_p(f"{key}.bias", path + ("bias",)))
    return out


def _conv(key: str, path: Path, bias: bool = False) -> list[Entry]:
    return _linear(key, path, bias, layout="conv")


def _norm(key: str, path: Path) -> list[Entry]:
    return [_p(f"{key}.weight", path + ("scale",)), _p(f"{key}.bias", path + ("bias",))]


def _batchnorm(key: str, path: Path) -> list[Entry]:
    return _norm(key, path) + [
        Entry(f"{key}.running_mean", "batch_stats", path + ("mean",), "copy"),
        Entry(f"{key}.running_var", "batch_stats", path + ("var",), "copy"),
    ]


def _mlp(key: str, path: Path, second: int = 2) -> list[Entry]:
    """``Sequential(Linear, GELU, [Dropout], Linear)`` -> our ``MLP`` (``fc1``, ``fc2``)."""
    return _linear(f"{key}.0", path + ("fc1",)) + _linear(f"{key}.{second}", path + ("fc2",))


def _mha(key: str, path: Path) -> list[Entry]:
    return [
        _p(f"{key}.in_proj_weight", path + ("in_proj_kernel",), "linear"),
        _p(f"{key}.in_proj_bias", path + ("in_proj_bias",)),
    ] + _linear(f"{key}.out_proj", path + ("out_proj",))


def vit_entries(prefix: str, path: Path, vit: ViTConfig) -> list[Entry]:
    """DINOv2 (DA-V2 naming, keys under ``prefix``) -> our :class:`DinoViT` at ``path``."""
    out = [
        _p(prefix + "cls_token", path + ("cls_token",)),
        _p(prefix + "pos_embed", path + ("pos_embed",)),
        _p(prefix + "patch_embed.proj.weight", path + ("patch_embed_kernel",), "conv"),
        _p(prefix + "patch_embed.proj.bias", path + ("patch_embed_bias",)),
    ]
    for i in range(vit.depth):
        k, q = f"{prefix}blocks.{i}.", path + (f"blocks_{i}",)
        out += _norm(k + "norm1", q + ("norm1",))
        out += _linear(k + "attn.qkv", q + ("attn", "qkv"))
        out += _linear(k + "attn.proj", q + ("attn", "proj"))
        out.append(_p(k + "ls1.gamma", q + ("ls1_gamma",)))
        out += _norm(k + "norm2", q + ("norm2",))
        out += _linear(k + "mlp.fc1", q + ("fc1",))
        out += _linear(k + "mlp.fc2", q + ("fc2",))
        out.append(_p(k + "ls2.gamma", q + ("ls2_gamma",)))
    return out + _norm(prefix + "norm", path + ("norm",))


def _resnet_entries(prefix: str, path: Path, context_blocks: int) -> list[Entry]:
    out = _conv(prefix + "conv1", path + ("conv1",)) + _batchnorm(prefix + "bn1", path + ("bn1",))
    for layer in (1, 2):
        for block in (0, 1):
            k, q = f"{prefix}layer{layer}.{block}.", path + (f"layer{layer}_{block}",)
            out += _conv(k + "conv1", q + ("conv1",)) + _batchnorm(k + "bn1", q + ("bn1",))
            out += _conv(k + "conv2", q + ("conv2",)) + _batchnorm(k + "bn2", q + ("bn2",))
            if layer == 2 and block == 0:
                out += _conv(k + "downsample.0", q + ("downsample_conv",))
                out += _batchnorm(k + "downsample.1", q + ("downsample_bn",))
    out += _conv(prefix + "proj", path + ("proj",)) + _norm(prefix + "proj_norm", path + ("proj_norm",))
    for i in range(context_blocks):
        k, q = f"{prefix}context.{i}.net.", path + (f"context_{i}",)
        out += _conv(k + "0", q + ("conv1",)) + _norm(k + "1", q + ("norm1",))
        out += _conv(k + "3", q + ("conv2",)) + _norm(k + "4", q + ("norm2",))
    return out


def image_branch_entries(prefix: str, config: Stage1Config) -> list[Entry]:
    """The image branch (``{prefix}image_encoder.*``, ``image_norm``, ``image_mixer``; official
    stage 1 and the refiner's copy) -> our :class:`ImageEncoder` at ``image_encoder``."""
    img = ("image_encoder",)
    out = vit_entries(prefix + "image_encoder.backbone.", img + ("backbone",), config.vit)
    out += _linear(prefix + "image_encoder.proj", img + ("proj",), layout="conv1x1")
    out += _mlp(prefix + "image_encoder.pos_mlp", img + ("pos_mlp",))
    out += _norm(prefix + "image_norm", img + ("image_norm",))
    for i in range(config.image_layers):
        k, q = f"{prefix}image_mixer.layers.{i}.", img + (f"mixer_layers_{i}",)
        out += _mha(k + "self_attn", q + ("self_attn",))
        out += _linear(k + "linear1", q + ("linear1",)) + _linear(k + "linear2", q + ("linear2",))
        out += _norm(k + "norm1", q + ("norm1",)) + _norm(k + "norm2", q + ("norm2",))
    return out + _norm(prefix + "image_mixer.norm", img + ("mixer_norm",))


def stage1_entries(config: Stage1Config) -> list[Entry]:
    """Every official stage-1 parameter/statistic key and its place in :class:`Stage1Model`."""
    if config.image_backbone != "dinov2_vits14":
        raise InputError(
            f"official stage-1 weights hold a DINOv2 backbone; this config uses {config.image_backbone!r}"
        )
    ce, mp = "condition_encoder.", ("map_encoder",)
    out = image_branch_entries(ce, config)
    out += _resnet_entries(ce + "map_encoder.", mp + ("floorplan",), config.map_context_blocks)
    out += _linear(ce + "map_projection", mp + ("projection",), bias=False, layout="conv1x1")
    out += _mlp(ce + "map_pos_mlp", mp + ("pos_mlp",))
    out += _norm(ce + "map_norm", mp + ("norm",))
    out += _mha(ce + "map_image_attn", mp + ("image_attn",))
    out += _norm(ce + "map_image_norm", mp + ("image_norm",))
    out += _mlp(ce + "map_ffn", mp + ("ffn",), second=3)
    out += _norm(ce + "map_ffn_norm", mp + ("ffn_norm",))

    dn = ("denoiser",)
    out += _mlp("denoiser.pose_mlp", dn + ("pose_mlp",))
    out += _mlp("denoiser.time_embedding.mlp", dn + ("time_embedding",))
    out += _linear("denoiser.image_global_projection", dn + ("image_global_projection",))
    for i in range(config.denoiser_layers):
        k, q = f"denoiser.blocks.{i}.", dn + (f"blocks_{i}",)
        for name in ("query", "key", "value", "output"):
            out += _linear(k + f"cross_attn.{name}", q + ("cross_attn", name))
        if config.relative_bias:  # always in official checkpoints; absent in our ablation
            out += _mlp(k + "cross_attn.relative_bias", q + ("cross_attn", "relative_bias"))
        out += _norm(k + "cross_norm", q + ("cross_norm",))
        out += _mlp(k + "ffn", q + ("ffn",), second=3)
        out += _norm(k + "ffn_norm", q + ("ffn_norm",))
    out += _norm("denoiser.output.0", dn + ("output_norm",))
    out += _linear("denoiser.output.1", dn + ("output_mlp", "fc1"))
    out += _linear("denoiser.output.3", dn + ("output_mlp", "fc2"))
    return out


REFINER = "refiner."
# Keys of the official refiner the dense forward never reads (inherited from its
# query-regression parent class), plus the backbone's mask token.
REFINER_UNUSED = tuple(REFINER + k + "." for k in (
    "image_attn", "image_attn_norm", "map_attn", "map_attn_norm", "ffn", "ffn_norm", "delta_head", "score_head",
)) + (REFINER + "query_token", REFINER + "image_encoder.backbone.mask_token")


def _head(key: str, path: Path) -> list[Entry]:
    """``Sequential(LayerNorm, Linear, GELU, Linear)`` -> our refiner ``Head``."""
    return _norm(f"{key}.0", path + ("norm",)) + _linear(f"{key}.1", path + ("fc1",)) + _linear(f"{key}.3", path + ("fc2",))


def refiner_entries(config: RefinerConfig) -> list[Entry]:
    """Every official dense-refiner key (``refiner.*``) and its place in :class:`DenseRefiner`;
    the image-branch copy only with ``config.own_image_branch``."""
    r = REFINER
    out = image_branch_entries(r, config.image) if config.own_image_branch else []
    out += _resnet_entries(r + "local_map_encoder.", ("local_map_encoder",), config.map_context_blocks)
    out += _mlp(r + "map_pos_mlp", ("map_pos_mlp",)) + _norm(r + "map_norm", ("map_norm",))
    out += _mlp(r + "pose_mlp", ("pose_mlp",))
    out += _linear(r + "image_global_projection", ("image_global_projection",))
    out += _mha(r + "dense_image_attn", ("dense_image_attn",))
    out += _norm(r + "dense_image_attn_norm", ("dense_image_attn_norm",))
    out += _mlp(r + "dense_ffn", ("dense_ffn",), second=3) + _norm(r + "dense_ffn_norm", ("dense_ffn_norm",))
    for name in ("heatmap_head", "theta_head", "dense_score_head"):
        out += _head(r + name, (name,))
    return out


@functools.lru_cache(maxsize=8)
def refiner_variable_shapes(config: RefinerConfig) -> dict[str, Any]:
    """Shapes of :class:`DenseRefiner`'s ``params`` and ``batch_stats`` (no computation)."""
    model = DenseRefiner(config)
    s, d = config.crop_out_size, config.feature_dim
    args = (jnp.zeros((1, s, s, config.map_channels)), jnp.zeros((1, 3)), jnp.ones((1, 2)), jnp.zeros((1, 2, d)))
    shapes = jax.eval_shape(model.init, jax.random.key(0), *args)
    if config.own_image_branch:  # init does not reach the image branch: add its shapes
        p = config.image.vit.patch_size
        img = jax.eval_shape(
            lambda k: model.init(k, jnp.zeros((1, p, p, 3)), method=DenseRefiner.encode_image), jax.random.key(0)
        )
        shapes = {**shapes, "params": {**shapes["params"], **img["params"]}}
    return shapes


def convert_refiner(state_dict: Mapping[str, Any], config: RefinerConfig) -> Converted:
    """An official dense-refiner ``state_dict`` (keys ``refiner.*``) -> :class:`DenseRefiner` variables.

    Set aside: :data:`REFINER_UNUSED` and ``num_batches_tracked``. Without
    ``config.own_image_branch`` the image-branch copy is set aside too (the caller has checked
    that it equals stage 1's)."""
    unused = REFINER_UNUSED
    if not config.own_image_branch:
        unused = unused + tuple(REFINER + k for k in ("image_encoder.", "image_norm.", "image_mixer."))
    return convert(state_dict, refiner_entries(config), refiner_variable_shapes(config),
                   ignore=(unused, (".num_batches_tracked",)))


@functools.lru_cache(maxsize=8)
def stage1_variable_shapes(config: Stage1Config) -> dict[str, Any]:
    """Shapes of :class:`Stage1Model`'s ``params`` and ``batch_stats`` (no computation)."""
    model = Stage1Model(config)
    p = config.vit.patch_size
    args = (
        jnp.zeros((1, p, p, 3)),
        jnp.zeros((1, 16, 16, config.map_channels)),
        jnp.zeros((1, 1, 4)),
        jnp.zeros((1, 1), jnp.int32),
        jnp.ones((1, 2)),
        0.02,
    )
    return jax.eval_shape(model.init, jax.random.key(0), *args)


@functools.lru_cache(maxsize=8)
def vit_param_shapes(vit: ViTConfig) -> dict[str, Any]:
    p = vit.patch_size
    return jax.eval_shape(DinoViT(vit).init, jax.random.key(0), jnp.zeros((1, p, p, 3)))["params"]


@dataclasses.dataclass
class Converted:
    """Result of a conversion: Flax collections plus what was set aside."""

    params: dict
    batch_stats: dict
    buffers: dict[str, np.ndarray]  # the stage-1 diffusion schedule, official names
    ignored: list[str]  # official keys the forward pass never reads

    @property
    def variables(self) -> dict:
        out = {"params": self.params}
        if self.batch_stats:
            out["batch_stats"] = self.batch_stats
        return out


def _flatten(tree: Mapping, prefix: Path = ()) -> dict[Path, Any]:
    out = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, prefix + (k,)))
        else:
            out[prefix + (k,)] = v
    return out


def _set(tree: dict, path: Path, value) -> None:
    for k in path[:-1]:
        tree = tree.setdefault(k, {})
    tree[path[-1]] = value


def _summary(what: str, items: list[str], limit: int = 6) -> str:
    shown = ", ".join(items[:limit]) + (f", ... ({len(items) - limit} more)" if len(items) > limit else "")
    return f"{len(items)} {what}: {shown}"


def convert(
    state_dict: Mapping[str, Any],
    entries: Iterable[Entry],
    expected: Mapping[str, Any],
    ignore: tuple[tuple[str, ...], tuple[str, ...]] = ((), ()),
    buffers: tuple[str, ...] = (),
) -> Converted:
    """Apply ``entries`` to ``state_dict`` strictly against ``expected`` collection shapes.

    ``ignore = (prefixes, suffixes)`` names keys that are set aside; ``buffers`` exact keys that
    are returned as they are.
    """
    entries = list(entries)
    by_key = {e.key: e for e in entries}
    if len(by_key) != len(entries):
        raise AssertionError("weights: an official key is mapped twice")
    expected_flat = {
        (c,) + path: leaf
        for c, tree in expected.items()
        for path, leaf in _flatten(tree).items()
    }
    targets = {(e.collection,) + e.path for e in entries}
    unmapped = sorted("/".join(p) for p in expected_flat.keys() - targets)
    if unmapped:  # a bug in the mapping tables, not in the user's file
        raise AssertionError(_summary("model leaves without an official key", unmapped))

    out: dict[str, dict] = {"params": {}, "batch_stats": {}}
    kept: dict[str, np.ndarray] = {}
    ignored, unexpected, bad_shape = [], [], []
    prefixes, suffixes = ignore
    for key, value in state_dict.items():
        entry = by_key.get(key)
        if entry is None:
            if key in buffers:
                kept[key] = np.asarray(value)
            elif key.startswith(prefixes) or key.endswith(suffixes):
                ignored.append(key)
            else:
                unexpected.append(key)
            continue
        array = _LAYOUTS[entry.layout](np.asarray(value, dtype=np.float32))
        want = tuple(expected_flat[(entry.collection,) + entry.path].shape)
        if array.shape != want:
            bad_shape.append(f"{key} {tuple(np.shape(value))} -> {array.shape}, model wants {want}")
            continue
        _set(out[entry.collection], entry.path, np.ascontiguousarray(array))
    missing = sorted(set(by_key) - set(state_dict)) + sorted(set(buffers) - set(state_dict))
    problems = []
    if unexpected:
        problems.append(_summary("unexpected keys", sorted(unexpected)))
    if missing:
        problems.append(_summary("missing keys", missing))
    if bad_shape:
        problems.append(_summary("shape mismatches", bad_shape, 3))
    if problems:
        raise InputError("state dict does not match the model: " + "; ".join(problems))
    return Converted(out["params"], out["batch_stats"], kept, sorted(ignored))


def convert_stage1(state_dict: Mapping[str, Any], config: Stage1Config) -> Converted:
    """An official stage-1 ``state_dict`` (``PoseQueryDiffusionLocalizer``) -> our variables.

    Set aside: ``*.num_batches_tracked`` and the backbone's ``mask_token`` (never read);
    returned in ``buffers``: the four diffusion-schedule buffers.
    """
    return convert(
        state_dict,
        stage1_entries(config),
        stage1_variable_shapes(config),
        ignore=((STAGE1_BACKBONE + "mask_token",), (".num_batches_tracked",)),
        buffers=SCHEDULE_BUFFERS,
    )


def convert_dav2(state_dict: Mapping[str, Any], vit: ViTConfig = ViTConfig()) -> dict:
    """DA-V2 ``depth_anything_v2_vits.pth`` -> :class:`DinoViT` params (``pretrained.*``).

    The depth head (``depth_head.*``) and ``pretrained.mask_token`` are set aside.
    """
    done = convert(
        state_dict,
        vit_entries(DAV2_BACKBONE, (), vit),
        {"params": vit_param_shapes(vit)},
        ignore=(("depth_head.", DAV2_BACKBONE + "mask_token"), ()),
    )
    return done.params


def with_backbone(params: Mapping, backbone: Mapping) -> dict:
    """``params`` of :class:`Stage1Model` with the image backbone replaced (e.g. from DA-V2)."""
    out = dict(params)
    out["image_encoder"] = dict(params["image_encoder"], backbone=backbone)
    return out
