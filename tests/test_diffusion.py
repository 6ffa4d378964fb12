import math

import pytest
import torch

from edge.model.codec import MotionCodec
from edge.model.diffusion import (
    Guidance,
    NoiseSchedule,
    denoise,
    diffusion_loss,
    make_scheduler,
    sampling_steps,
    split_prediction,
    training_target,
)
from edge.model.motion import Normalisation
from edge.model.network import ModelConfig, TransFusion


def test_cosine_schedule_values():
    s = NoiseSchedule(1000, "cosine")
    ab = s.alpha_bar
    f = lambda t: math.cos((t / 1000 + 0.008) / 1.008 * math.pi / 2) ** 2
    assert ab[0].item() == pytest.approx(f(1) / f(0), rel=1e-9)
    assert ab[499].item() == pytest.approx(f(500) / f(0), rel=1e-6)
    assert (ab[1:] < ab[:-1]).all()
    assert ab[-1].item() < 1e-4
    assert s.betas.max().item() <= 0.999
    assert s.level(-1).item() == 1.0


def test_sampling_steps_trailing():
    assert sampling_steps(1000, 1) == [999]
    assert sampling_steps(1000, 4) == [999, 749, 499, 249]
    s = sampling_steps(1000, 100)
    assert s[0] == 999 and s[-1] == 9 and len(set(s)) == 100
    assert sampling_steps(1000, 100, "leading")[:2] == [990, 980] and sampling_steps(1000, 100, "leading")[-1] == 0
    assert sampling_steps(1000, 20, "leading")[0] == 950


@pytest.mark.parametrize("prediction", ["eps", "x0", "v"])
def test_prediction_targets_invert(prediction):
    x0, eps = torch.randn(4, 20, 6), torch.randn(4, 20, 6)
    ab = torch.tensor([0.9, 0.5, 0.1, 0.01])
    x_t = ab.sqrt()[:, None, None] * x0 + (1 - ab).sqrt()[:, None, None] * eps
    out = training_target(x0, eps, ab, prediction)
    x0_hat, eps_hat = split_prediction(out, x_t, ab, prediction)
    assert torch.allclose(x0_hat, x0, atol=1e-4)
    assert torch.allclose(eps_hat, eps, atol=1e-4)


def _setup(prediction="eps", dct_rows=12):
    cfg = ModelConfig(observed=10, horizon=30, dct_rows=dct_rows, features=6, width=32, heads=4, depth=3, ff_width=64,
                      dropout=0.0, prediction=prediction)
    torch.manual_seed(0)
    net = TransFusion(cfg).eval()
    for p in net.motion_out.parameters():  # an untrained but non-trivial network
        torch.nn.init.normal_(p, std=0.5)
    codec = MotionCodec(cfg, Normalisation.identity(cfg.features))
    obs = torch.randn(2, cfg.observed, cfg.features).cumsum(1) * 0.1
    return cfg, net, codec, obs, codec.condition(obs)


@pytest.mark.parametrize("name", ["ddim", "dpmsolver"])
def test_sampler_shapes_and_determinism(name):
    # the same scheduler twice: set_timesteps resets its state (DPM-Solver++'s previous step)
    cfg, net, codec, obs, obs_dct = _setup()
    scheduler = make_scheduler(name, NoiseSchedule(), cfg.prediction)
    guidance = Guidance(codec, cfg.observed)
    a = denoise(net, scheduler, obs_dct, 7, 5, torch.Generator().manual_seed(1), guidance=guidance)
    b = denoise(net, scheduler, obs_dct, 7, 5, torch.Generator().manual_seed(1), guidance=guidance)
    assert a.shape == (2, 7, cfg.dct_rows, cfg.features)
    assert torch.equal(a, b)
    assert torch.isfinite(a).all()


@pytest.mark.parametrize("per_coefficient", [False, True])
@pytest.mark.parametrize("target", ["window", "residual"])
def test_observed_frames_are_replaced_in_dct_space_as_in_the_time_domain(per_coefficient, target):
    """The guidance's closed form (one [L, L] product) equals decoding, replacing the observed frames and
    encoding again, for both normalisations; decoding only the future equals slicing the whole window."""
    cfg = ModelConfig(observed=10, horizon=30, dct_rows=12, features=6, width=32, heads=4, depth=2, ff_width=64)
    g = torch.Generator().manual_seed(3)
    shape = (cfg.dct_rows, cfg.features) if per_coefficient else (cfg.features,)
    norm = Normalisation((torch.randn(shape, generator=g) * 0.5).numpy(), (torch.rand(shape, generator=g) + 0.5).numpy())
    codec = MotionCodec(cfg, norm, target)
    x, known = torch.randn(4, 7, cfg.dct_rows, cfg.features, generator=g), torch.randn(4, 1, cfg.dct_rows, cfg.features,
                                                                                     generator=g)
    frames = codec.decode(x)
    frames[..., : cfg.observed, :] = codec.decode(known.expand_as(x))[..., : cfg.observed, :]
    expected = codec.encode(frames)
    assert torch.allclose(codec.replace_observed(x, known), expected, atol=1e-5)
    assert not torch.allclose(codec.replace_observed(x, known, 4), expected, atol=1e-3)  # the frame count is used
    observed = torch.randn(4, cfg.observed, cfg.features, generator=g)
    assert torch.allclose(codec.decode_future(x, observed), codec.decode_window(x, observed)[..., cfg.observed:, :],
                          atol=1e-5)


def test_observation_guidance_pins_the_observed_frames():
    """With a full DCT basis the replacement is exact: guided samples reproduce the observation, unguided do not."""
    cfg, net, codec, obs, obs_dct = _setup("x0", dct_rows=40)
    ddim = make_scheduler("ddim", NoiseSchedule(), "x0")
    run = lambda guidance: denoise(net, ddim, obs_dct, 5, 10, torch.Generator().manual_seed(0), guidance=guidance)
    g = codec.decode(run(Guidance(codec, cfg.observed)))[:, :, : cfg.observed]
    f = codec.decode(run(None))[:, :, : cfg.observed]
    target = obs[:, None]
    assert (g - target).abs().max().item() < 1e-4
    assert (f - target).abs().max().item() > 0.1


def test_observation_guidance_with_truncated_basis_on_a_trained_model(tiny_checkpoint):
    """The paper's setting (L < N): the observed frames of guided samples stay within centimetres of the observation."""
    from edge.model.checkpoint import load_checkpoint
    from edge.model.predictor import MotionPredictor, SamplingConfig
    from tests.conftest import SAMPLE
    from trainer.data.dataset import load_dataset

    ckpt = load_checkpoint(tiny_checkpoint)
    clip = load_dataset(SAMPLE).clips["S39"]["39_01"][None, :125]
    errors = {}
    for guidance in (True, False):
        p = MotionPredictor(ckpt, SamplingConfig(ddim_steps=10, guidance=guidance))
        feats, anchor = p._window_features(torch.as_tensor(clip))
        x = p.denoise(p.codec.condition(feats[:, :25]), 8, torch.Generator().manual_seed(0),
                      known=p.codec.known(feats[:, :25]))
        frames = p.codec.decode_window(x, feats[:, :25])[:, :, :25]
        truth = feats[:, None, :25]
        errors[guidance] = (frames - truth).reshape(1, 8, 25, -1, 3).norm(dim=-1).mean().item()
    assert errors[True] < 0.03, errors
    assert errors[True] < errors[False], errors


def test_classifier_free_guidance_scale_changes_samples():
    cfg, net, codec, obs, obs_dct = _setup()
    ddim = make_scheduler("ddim", NoiseSchedule(), "eps")
    a = denoise(net, ddim, obs_dct, 3, 4, torch.Generator().manual_seed(0), guidance_scale=1.0)
    b = denoise(net, ddim, obs_dct, 3, 4, torch.Generator().manual_seed(0), guidance_scale=2.0)
    assert not torch.allclose(a, b)


def test_warm_start_starts_from_the_given_sample():
    # an eps-network that predicts zero noise makes DDIM undo exactly the noise it added: from the given sample
    # noised to start_step (alpha_bar a, noise n) it returns init + sqrt((1 - a) / a) * n
    cfg, net, codec, obs, obs_dct = _setup()
    torch.nn.init.zeros_(net.motion_out.weight)
    torch.nn.init.zeros_(net.motion_out.bias)
    schedule = NoiseSchedule()
    ddim = make_scheduler("ddim", schedule, "eps")
    ddim.set_timesteps(2, start_step=199)
    assert ddim.timesteps == [199, 99]
    init = torch.randn(2, 3, cfg.dct_rows, cfg.features, generator=torch.Generator().manual_seed(5))
    out = denoise(net, ddim, obs_dct, 3, 2, torch.Generator().manual_seed(0), init=init, start_step=199)
    noise = torch.randn((6, cfg.dct_rows, cfg.features), generator=torch.Generator().manual_seed(0))
    a = schedule.level(199)
    torch.testing.assert_close(out, init + ((1 - a) / a).sqrt() * noise.view_as(init))
    assert ((1 - a) / a).sqrt() < 0.5  # so the output is near the given sample, not the noise

    # any network: the same given sample and noise give the same output, another given sample another one
    cfg, net, codec, obs, obs_dct = _setup("x0")
    ddim, guidance = make_scheduler("ddim", NoiseSchedule(), "x0"), Guidance(codec, cfg.observed)
    run = lambda start: denoise(net, ddim, obs_dct, 3, 2, torch.Generator().manual_seed(0), init=start,
                                start_step=None if start is None else 199, guidance=guidance)
    assert torch.equal(run(init), run(init))
    assert (run(init) - run(init + 1.0)).abs().max() > 0.1
    cold = run(None)
    assert (run(init) - cold).abs().max() > 0.1  # not ignored in favour of a fresh start


@pytest.mark.e2e
def test_loss_and_samplers_make_every_tensor_on_the_data_device():
    """Network and data on the meta device: a tensor made on the CPU beside them (what made the first CUDA step
    fail) raises 'not on the expected device'."""
    cfg = ModelConfig(observed=10, horizon=30, dct_rows=12, features=6, width=32, heads=4, depth=3, ff_width=64,
                      dropout=0.0, prediction="eps", condition_rows=True)
    net = TransFusion(cfg).to("meta")
    x0 = torch.zeros(4, cfg.dct_rows, cfg.features, device="meta")
    obs_dct = torch.zeros(4, cfg.dct_rows, cfg.features, device="meta")
    loss = diffusion_loss(net, NoiseSchedule(), x0, obs_dct, "eps", condition_drop=0.2)
    assert loss.device.type == "meta" and loss.dim() == 0
    codec = MotionCodec(cfg, Normalisation.identity(cfg.features)).to("meta")
    init = torch.zeros(4, 5, cfg.dct_rows, cfg.features, device="meta")
    guided = {"guidance": Guidance(codec, cfg.observed), "guidance_scale": 2.0}
    for scheduler in (make_scheduler("ddim", NoiseSchedule(), "eps", eta=0.5),
                      make_scheduler("dpmsolver", NoiseSchedule(), "eps")):
        for generator in (None, torch.Generator().manual_seed(0)):  # a CPU generator draws there, then moves
            out = denoise(net, scheduler, obs_dct, 5, 3, generator, **guided)
            assert out.device.type == "meta" and out.shape == (4, 5, cfg.dct_rows, cfg.features)
        assert denoise(net, scheduler, obs_dct, 5, 3, init=init, start_step=300, **guided).device.type == "meta"


def test_sampler_names_agree_with_the_settings():
    from edge.model.diffusion import SCHEDULERS
    from edge.model.sampling import SAMPLERS

    assert sorted(SCHEDULERS) == sorted(SAMPLERS)


def test_temperature_scales_the_initial_noise():
    # an eps-network that predicts zero noise makes DDIM a linear map of its start: the sample scales with it
    cfg, net, codec, obs, obs_dct = _setup()
    torch.nn.init.zeros_(net.motion_out.weight)
    torch.nn.init.zeros_(net.motion_out.bias)
    ddim = make_scheduler("ddim", NoiseSchedule(), "eps")
    full = denoise(net, ddim, obs_dct, 3, 4, torch.Generator().manual_seed(0))
    cool = denoise(net, ddim, obs_dct, 3, 4, torch.Generator().manual_seed(0), temperature=0.5)
    assert full.abs().max() > 1.0
    torch.testing.assert_close(cool, 0.5 * full)


@pytest.mark.parametrize("name", ["ddim", "dpmsolver"])
def test_a_scheduler_stepped_by_hand_is_the_loop_without_guidance(name):
    """``set_timesteps`` then ``step`` on the network's raw output, as diffusers' schedulers are used: the same
    sample as :func:`denoise` from the same noise; each step goes to ``prev_timestep``, the last to clean data."""
    cfg, net, _, _, obs_dct = _setup("v")
    scheduler = make_scheduler(name, NoiseSchedule(), "v")
    noise = torch.randn(2 * 3, cfg.dct_rows, cfg.features, generator=torch.Generator().manual_seed(2))
    expected = denoise(net, scheduler, obs_dct, 3, 4, noise=noise)
    scheduler.set_timesteps(4)
    assert scheduler.timesteps == [999, 749, 499, 249] and scheduler.prev_timestep == 749
    cond = net.embed_observation(obs_dct).repeat_interleave(3, dim=0)
    x = noise
    with torch.no_grad():
        for t in scheduler.timesteps:
            x = scheduler.step(net(x, torch.tensor([t]), cond), t, x)
    assert scheduler.prev_timestep == -1
    assert torch.equal(x.view(2, 3, cfg.dct_rows, cfg.features), expected)
