"""`BevPatchNet` end to end: every registered config runs forward; freezing; the shipped YAML configs;
building without weights for loading a checkpoint."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from app.models import DEMO_MODEL
from app.paths import config_file
from bevpf_core.config import ModelConfig, load_section
from bevpf_core.networks import (
    MODEL_CONFIGS,
    BevOutput,
    BevPatchNet,
    build_model,
    empty_model,
    feature_transform,
    lite_config,
    model_config,
)
from bevpf_core.training.checkpoint import load_checkpoint, read_checkpoint

RES = 0.3


def frame_inputs(config: ModelConfig, batch: int, gen: torch.Generator):
    """Random RGB and aerial crops; the depth of flat ground seen by a camera 1.5 m high, pitched 10° down."""
    side = config.ground_image_px
    f = side / 2
    K = torch.tensor([[f, 0.0, side / 2 - 0.5], [0.0, f, side / 2 - 0.5], [0.0, 0.0, 1.0]])
    c, s = math.cos(math.radians(10)), math.sin(math.radians(10))
    R = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]) @ torch.tensor(
        [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
    )
    T = torch.eye(4)
    T[:3, :3], T[2, 3] = R, 1.5
    v, u = torch.meshgrid(
        torch.arange(side, dtype=torch.float32), torch.arange(side, dtype=torch.float32), indexing="ij"
    )
    rays_z = (torch.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, torch.ones_like(u)], -1) @ R.T)[..., 2]
    depth = torch.where(rays_z < 0, -1.5 / rays_z.clamp(max=-1e-6), torch.zeros_like(rays_z))
    crop = config.aerial_crop_px
    half = crop * RES / 2
    T_local_crop = torch.tensor([[RES, 0.0, -half], [0.0, -RES, half], [0.0, 0.0, 1.0]])
    return dict(
        rgb=torch.rand(batch, 3, side, side, generator=gen),
        depth_m=depth.expand(batch, side, side).clone(),
        K=K.expand(batch, 3, 3).clone(),
        T_robot_camera=T.expand(batch, 4, 4).clone(),
        crop=torch.rand(batch, 3, crop, crop, generator=gen),
        T_local_feat=feature_transform(T_local_crop),
    )


def check_forward(net: BevPatchNet, batch: int, num_particles: int) -> None:
    cfg = net.config
    gen = torch.Generator().manual_seed(0)
    inp = frame_inputs(cfg, batch, gen)
    bev = net.encode_ground(inp["rgb"], inp["depth_m"], inp["K"], inp["T_robot_camera"], RES)
    cells, dim = cfg.bev_cells, cfg.feature_dim
    assert bev.G.shape == (batch, dim, cells, cells)
    assert bev.C_logits.shape == bev.valid.shape == (batch, 1, cells, cells)
    assert bev.valid.dtype == torch.bool and bev.log_sigma2.shape == bev.res_m_per_px.shape == (batch,)
    # Flat ground fills a wedge of the grid, densely near the robot, sparsely far out: 8.5 % of the cells for
    # `lite` (points lifted at half the image resolution), 11 % for `paper` (every pixel), 3.2 % for `paper_fast`.
    assert (bev.valid.flatten(1).sum(1) > 0.02 * cells * cells).all()
    for t in (bev.G, bev.C_logits, bev.log_sigma2):
        assert torch.isfinite(t).all()
    F = net.encode_aerial(inp["crop"])
    assert F.shape == (batch, dim, cfg.aerial_crop_px // 4, cfg.aerial_crop_px // 4) and torch.isfinite(F).all()
    poses = torch.cat(
        [5 * torch.randn(batch, num_particles, 2, generator=gen), torch.rand(batch, num_particles, 1, generator=gen)],
        -1,
    )
    scores = net.score(bev, F, poses, inp["T_local_feat"].expand(batch, 3, 3))
    assert scores.shape == (batch, num_particles) and torch.isfinite(scores).all() and (scores.abs() <= 1).all()
    first = BevOutput(**{key: value[:1] for key, value in vars(bev).items()})
    single = net.score(first, F[:1], poses[0], inp["T_local_feat"])  # one frame: (N, 3) poses → (N,)
    torch.testing.assert_close(single, scores[0])


def test_lite_forward(seeded):
    with torch.inference_mode():
        check_forward(build_model("lite").eval(), batch=2, num_particles=16)


@pytest.mark.slow
def test_paper_forward_at_full_size(seeded):
    """512² ground image, 768² aerial crop, 224² BEV, D = 32 (random weights: no download here)."""
    with torch.inference_mode():
        check_forward(build_model("paper").eval(), batch=1, num_particles=8)


def tiny_config(**changes) -> ModelConfig:
    base = lite_config().model_dump()
    base.update(ground_image_px=64, bev_cells=32, aerial_crop_px=64, **changes)
    return ModelConfig(**base)


def test_frozen_backbones_get_no_gradients_while_the_heads_train(seeded):
    net = build_model(tiny_config(freeze_ground_backbone=True, freeze_aerial_backbone=False)).train()
    gen = torch.Generator().manual_seed(1)
    inp = frame_inputs(net.config, 2, gen)
    bev = net.encode_ground(inp["rgb"], inp["depth_m"], inp["K"], inp["T_robot_camera"], RES)
    F = net.encode_aerial(inp["crop"])
    poses = torch.cat([2 * torch.randn(2, 4, 2, generator=gen), torch.rand(2, 4, 1, generator=gen)], -1)
    loss = net.score(bev, F, poses, inp["T_local_feat"].expand(2, 3, 3)).sum() + bev.log_sigma2.sum()
    loss.backward()
    assert not net.ground_encoder.backbone.model.training  # frozen: eval even in train mode
    assert all(p.grad is None for p in net.ground_encoder.backbone.parameters())
    for part in (
        net.ground_encoder.head,
        net.bev_mapper,
        net.bev_encoder,
        net.aerial_encoder.backbone,
        net.aerial_encoder.decoder,
    ):
        grads = [p.grad for p in part.parameters()]
        assert all(g is not None for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0, type(part).__name__


def test_authors_bev_encoder_variant(seeded):
    """The authors' code: 2 residual blocks + 3 self-attention blocks with positional encoding."""
    net = build_model(tiny_config(bev_residual_blocks=2, bev_attention_blocks=3, bev_attention_heads=4)).eval()
    assert len(net.bev_encoder.attention) == 3 and len(net.bev_encoder.residual) == 2
    with torch.inference_mode():
        check_forward(net, batch=1, num_particles=4)


def test_paper_is_the_authors_architecture():
    """`paper` builds what the authors' code builds: features upsampled ×4 to the 512² depth image, a 3×3-conv
    weight net with GroupNorm and a temperature, 2 residual + 3 attention blocks with positional encoding,
    a 3-level BEV UPerNet, fixed-stride pyramid pooling in both UPerNets."""
    net = empty_model("paper")
    c = net.config
    assert c.ground_image_px // c.ground_feature_stride * c.lift_upsample == 512
    mapper = net.bev_mapper
    assert mapper.upsample == 4 and not hasattr(mapper, "weight_mlp")
    conv, norm, _, out = mapper.weight_conv
    assert conv.kernel_size == (3, 3) and conv.padding == (1, 1) and conv.bias is None
    assert (conv.in_channels, conv.out_channels) == (129, 64) and isinstance(norm, torch.nn.GroupNorm)
    assert out.kernel_size == (1, 1) and out.bias is not None and mapper.log_temperature.shape == ()
    enc = net.bev_encoder
    assert len(enc.residual) == 2 and len(enc.attention) == 3 and enc.positional_encoding
    assert len(enc.upernet.lateral) + 1 == 3 and enc.factor == 4  # 224² → 112² → 56²
    for ppm in (enc.upernet.ppm, net.ground_encoder.head.ppm):
        assert [type(stage[0]).__name__ for stage in ppm.stages] == ["StridedAvgPool"] * 4
    block = enc.attention[0]
    assert block.heads == 8 and block.to_query.bias is None and block.to_key_value.bias is None
    assert block.norm_query is not block.norm_source and block.out_proj[0].bias is not None
    assert all(layer.bias is None for layer in block.mlp if isinstance(layer, torch.nn.Linear))


def test_paper_fast_keeps_the_cheaper_choices():
    net = empty_model("paper_fast")
    c = net.config
    assert c.model_dump(exclude={"name"}) == ModelConfig().model_dump(exclude={"name"})  # the schema defaults
    assert net.bev_mapper.upsample == 1 and not hasattr(net.bev_mapper, "weight_conv")
    assert net.bev_mapper.weight_mlp[0].kernel_size == (1, 1)
    enc = net.bev_encoder
    assert len(enc.residual) == 3 and len(enc.attention) == 0 and len(enc.upernet.lateral) + 1 == 4
    assert all(isinstance(stage[0], torch.nn.AdaptiveAvgPool2d) for stage in enc.upernet.ppm.stages)


def test_paper_levels_have_the_published_shapes(seeded):
    """On a real forward of the paper's mapper and BEV encoder: 512² points feed the 3×3 weight net, attention
    runs over 56 × 56 = 3136 tokens of 128 channels, UPerNet fuses 224², 112², 56²."""
    c = model_config("paper")
    # The paper's mapper and BEV encoder with real weights; timm's small test backbones stand in for ConvNeXt-Tiny.
    built = build_model(c.model_copy(update={"ground_backbone": "test_convnext", "aerial_backbone": "test_convnext"}))
    mapper, encoder = built.bev_mapper.eval(), built.bev_encoder.eval()
    seen: dict[str, object] = {}

    def record(name, shape_of):
        def hook(module, args, output):  # returns None: the output is left as it is
            seen[name] = shape_of(args[0])

        return hook

    hooks = [
        mapper.weight_conv.register_forward_hook(record("weight_net_in", lambda x: tuple(x.shape))),
        encoder.attention[0].register_forward_hook(record("tokens", lambda x: tuple(x.shape))),
        encoder.upernet.register_forward_hook(record("levels", lambda xs: tuple(tuple(x.shape[-2:]) for x in xs))),
    ]
    inp = frame_inputs(c, 1, torch.Generator().manual_seed(5))
    features = torch.randn(1, c.ground_hidden_dim, 128, 128, generator=torch.Generator().manual_seed(6))
    with torch.inference_mode():
        bev, valid = mapper(features, inp["depth_m"], inp["K"], inp["T_robot_camera"], torch.tensor([RES]), (512, 512))
        G, C_logits, log_sigma2 = encoder(bev, valid)
    for hook in hooks:
        hook.remove()
    assert seen == {"weight_net_in": (1, 129, 512, 512), "tokens": (1, 56 * 56, 128),
                    "levels": ((224, 224), (112, 112), (56, 56))}
    assert G.shape == (1, 32, 224, 224) and C_logits.shape == (1, 1, 224, 224) and torch.isfinite(log_sigma2).all()
    # Every ground pixel lifted: the flat ground fills 11 % of the cells (3.2 % at feature resolution, `paper_fast`).
    assert 0.06 < float(valid.float().mean()) < 0.2


def test_an_old_paper_checkpoint_does_not_load_into_the_new_paper():
    """`paper` before it matched the authors' code is `paper_fast`: its weights fail a strict load, naming the
    modules that differ."""
    old = empty_model("paper_fast").state_dict()
    with pytest.raises(RuntimeError) as info:
        empty_model("paper").load_state_dict(old, strict=True, assign=True)
    message = str(info.value)
    for key in ("bev_encoder.attention.0.to_query.weight", "bev_mapper.weight_conv.0.weight",
                "bev_mapper.log_temperature", "bev_encoder.residual.2.body.2.weight", "bev_mapper.weight_mlp.0.weight"):
        assert key in message


def test_configs_without_the_new_fields_rebuild_todays_choices():
    """Checkpoints store their config; one saved before `lift_weight_net`, `bev_positional_encoding` and
    `upernet_pooling` existed validates to what it was built with (the shipped `lite` ones included)."""
    stored = lite_config().model_dump(mode="json")
    for key in ("lift_weight_net", "bev_positional_encoding", "upernet_pooling"):
        stored.pop(key)
    assert ModelConfig.model_validate(stored) == lite_config()


def test_strided_pooling_needs_six_cells_at_the_coarsest_level():
    with pytest.raises(ValueError, match="needs ≥ 6 cells there; got 2 from ground_image_px, 4 from bev_cells"):
        tiny_config(upernet_pooling="strided")


def test_resolution_can_differ_per_frame(seeded):
    net = build_model(tiny_config()).eval()
    inp = frame_inputs(net.config, 2, torch.Generator().manual_seed(2))
    with torch.inference_mode():
        bev = net.encode_ground(inp["rgb"], inp["depth_m"], inp["K"], inp["T_robot_camera"], torch.tensor([0.2, 0.5]))
    assert bev.res_m_per_px.tolist() == pytest.approx([0.2, 0.5])
    assert bev.valid[0].sum() > bev.valid[1].sum()  # the same ground covers fewer, larger cells


def test_ground_image_size_must_suit_the_backbone(seeded):
    net = build_model(tiny_config())
    inp = frame_inputs(net.config, 1, torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="multiple of 32, got 60×64"):
        net.encode_ground(inp["rgb"][..., :60, :], inp["depth_m"], inp["K"], inp["T_robot_camera"], RES)
    with pytest.raises(ValueError, match="multiple of 16, got 64×40"):
        net.encode_aerial(inp["crop"][..., :40])


@pytest.mark.parametrize("name", sorted(MODEL_CONFIGS))
def test_shipped_yaml_equals_the_registered_config(name):
    assert load_section(config_file("model", name), ModelConfig) == model_config(name)


def test_registry_errors_and_copies():
    with pytest.raises(KeyError, match=r"unknown model 'big'; registered: \['lite', 'paper', 'paper_fast'\]"):
        model_config("big")
    a = model_config("lite")
    a.feature_dim = 8
    assert model_config("lite").feature_dim == 16


def test_config_rejects_bev_sizes_the_encoder_cannot_halve():
    with pytest.raises(ValueError, match=r"bev_cells=100 must be a multiple of 2\*\*bev_residual_blocks = 8"):
        ModelConfig(bev_cells=100)
    with pytest.raises(ValueError, match="bev_hidden_dim=36 must be a multiple of 4"):
        ModelConfig(bev_hidden_dim=36, bev_attention_blocks=3, bev_attention_heads=8)


def test_ground_inputs_are_checked_where_they_enter(seeded):
    net = build_model(tiny_config())
    inp = frame_inputs(net.config, 2, torch.Generator().manual_seed(0))
    args = dict(
        rgb=inp["rgb"], depth_m=inp["depth_m"], K=inp["K"], T_robot_camera=inp["T_robot_camera"], res_m_per_px=RES
    )
    cases = {
        "K": (inp["K"][:1], r"K must have shape \(2, 3, 3\) for B = 2 images, got \(1, 3, 3\)"),
        "T_robot_camera": (inp["T_robot_camera"][:, :3], r"T_robot_camera must have shape \(2, 4, 4\)"),
        "depth_m": (inp["depth_m"][:, None], r"depth_m must have shape \(2, ·, ·\)"),
        "res_m_per_px": (torch.tensor([0.3, 0.3, 0.3]), "res_m_per_px must be one positive value or 2"),
    }
    for key, (value, message) in cases.items():
        with pytest.raises(ValueError, match=message):
            net.encode_ground(**{**args, key: value})
    with pytest.raises(ValueError, match="depth_m must be float metres, got torch.int32"):
        net.encode_ground(**{**args, "depth_m": (1000 * inp["depth_m"]).int()})


def test_empty_model_holds_no_weights_and_draws_no_random_numbers():
    state = torch.get_rng_state()
    net = empty_model("lite")
    assert torch.equal(torch.get_rng_state(), state)
    weights = net.state_dict()
    assert weights and all(t.is_meta for t in weights.values())
    constants = {name: b for name, b in net.named_buffers() if name not in weights}
    parts = ("aerial_encoder", "ground_encoder")
    assert sorted(constants) == [f"{part}.backbone.{c}" for part in parts for c in ("mean", "std")]
    assert not any(b.is_meta for b in constants.values())  # no state dict restores them


def test_a_checkpoint_loads_bit_identically_to_loading_over_initialised_weights(seeded):
    """`load_checkpoint` builds the network on the meta device; the shipped demo model comes out as
    building it with initialised weights and loading the checkpoint over them did: every tensor and
    every output equal bit for bit."""
    net, info = load_checkpoint(DEMO_MODEL)
    before = build_model(info.model_config)
    weights = read_checkpoint(DEMO_MODEL)["model"]
    before.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in weights.items()})
    before.eval()
    tensors = dict(itertools.chain(net.named_parameters(), net.named_buffers()))
    expected = dict(itertools.chain(before.named_parameters(), before.named_buffers()))
    assert tensors.keys() == expected.keys()
    for name, t in tensors.items():
        e = expected[name]
        assert (t.dtype, t.device, t.stride()) == (e.dtype, e.device, e.stride()), name
        assert t.requires_grad == e.requires_grad, name
        assert torch.equal(t, e), name
    inp = frame_inputs(info.model_config, 1, torch.Generator().manual_seed(3))
    poses = torch.cat([4 * torch.randn(64, 2, generator=torch.Generator().manual_seed(4)), torch.zeros(64, 1)], -1)
    with torch.inference_mode():
        outputs = []
        for model in (net, before):
            bev = model.encode_ground(inp["rgb"], inp["depth_m"], inp["K"], inp["T_robot_camera"], RES)
            F = model.encode_aerial(inp["crop"])
            outputs.append([*vars(bev).values(), F, model.score(bev, F, poses, inp["T_local_feat"])])
    for a, b in zip(*outputs, strict=True):
        assert torch.equal(a, b)
