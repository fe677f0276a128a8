"""The CLDM (e2t.models.cldm, e2t.models.autoencoder) and its stages' training
(e2t.learn.cldm_stages): shapes, the joining of pieces, the sampler against exact
oracles (v and epsilon), and a toy CLDM trained on synthetic windows (CPU, tiny
configuration)."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")
pytest.importorskip("lightning")

from e2t.models import cldm as C  # noqa: E402
from e2t.learn import cldm_stages as S  # noqa: E402
from e2t.models.autoencoder import Autoencoder1d, AutoencoderConfig  # noqa: E402
from e2t.learn.tasks import TASKS, Task  # noqa: E402

TOY = Task("emg2pose", "emg", "joint_angles", "no_ik_failure", 3, 2, False, ("angle_mae_deg",), "toy")


@pytest.fixture(autouse=True)
def one_thread():
    # two threads on a loaded 2-core machine spin against each other (10x slower)
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def toy(n: int, length: int = 64, seed: int = 0):
    """Windows of a 2-channel smooth target (half and whole sine cycles of random
    amplitude and phase) and a 3-channel input mixing it, with noise."""
    g = np.random.default_rng(seed)
    t = np.arange(length) / length
    y = np.zeros((n, 2, length))
    for c in range(2):
        for k in (0.5, 1.0):
            y[:, c] += g.normal(size=(n, 1)) * np.sin(2 * np.pi * (k * t[None] + g.random((n, 1))))
    w = np.array([[1.0, 0.5], [-0.7, 1.0], [0.3, -1.2]])
    x = np.einsum("ij,njl->nil", w, y) + 0.05 * g.normal(size=(n, 3, length))
    mask = np.ones((n, length), dtype=bool)
    mask[: n // 4, : length // 3] = False  # IK failures: left out
    y[: n // 4, :, : length // 3] = np.nan  # NaN where invalid, as the loader may give
    return torch.tensor(x, dtype=torch.float32), torch.tensor(y, dtype=torch.float32), torch.tensor(mask)


class _Windows(torch.utils.data.Dataset):
    def __init__(self, x, y, m):
        self.x, self.y, self.m = x, y, m

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return {"emg": self.x[i], "joint_angles": self.y[i], "no_ik_failure": self.m[i]}


def _loader(n=1024, seed=0):
    return torch.utils.data.DataLoader(_Windows(*toy(n, seed=seed)), batch_size=32, shuffle=True, generator=torch.Generator().manual_seed(seed))


def _masked_mse(pred, y, m):
    mm = m[:, None, :].expand_as(y)
    return float(((pred - y)[mm] ** 2).mean())


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = C.Cldm(3, 2, C.CldmConfig.small())
    out = tmp_path_factory.mktemp("cldm")
    losses = S.fit_loaders(model, TOY, _loader(), out, network="cldm-small", lr=3e-3, ae_steps={"emg": 100, "joint_angles": 500}, diffusion_steps=250, progress=False, log=lambda m: None)
    return model, losses, out


# ---------------------------------------------------------------------------
# shapes and joining


@pytest.mark.parametrize("name", list(TASKS))
def test_every_shape(name):
    t = TASKS[name]
    torch.manual_seed(0)
    m = C.build("cldm-small", t).eval()
    m.set_sampler("ddim", 2)
    p = m.cfg.sample_size
    assert (m.left_context, m.in_channels, m.out_channels, m.bounded) == (0, t.in_channels, t.out_channels, t.bounded)
    for length in (p // 2 + 3, p, 3 * p + 17):  # shorter (padded), exact, several pieces
        y = m(torch.randn(2, t.in_channels, length))
        assert tuple(y.shape) == (2, t.out_channels, length) and torch.isfinite(y).all()
        if t.bounded:
            assert y.min() >= 0 and y.max() <= 1
    z = m.input_ae.encode(torch.randn(2, t.in_channels, p))
    assert tuple(z.shape) == (2, m.cfg.input_ae.latent, p // m.cfg.input_ae.factor)
    assert tuple(m.output_ae.decode(torch.randn(2, m.cfg.output_ae.latent, p // m.cfg.output_ae.factor)).shape) == (2, t.out_channels, p)
    with pytest.raises(ValueError, match=f"\\(N, {t.in_channels}, L\\)"):
        m(torch.randn(1, t.in_channels + 1, p))
    with pytest.raises(ValueError, match="multiple of"):
        m.input_ae.encode(torch.randn(1, t.in_channels, p + 1))
    with pytest.raises(ValueError, match="unknown CLDM"):
        C.build("cldm-huge", t)
    with pytest.raises(ValueError, match="sampler"):
        m.set_sampler("euler")


def test_paper_configuration_shapes():
    cfg = C.CldmConfig.paper()
    assert (cfg.sample_size, cfg.unet_channels, cfg.timesteps, cfg.beta_start, cfg.beta_end) == (4000, (32, 64, 128, 256), 1000, 1e-4, 0.02)
    assert cfg.input_ae.channels == (32, 64, 64, 64) and cfg.input_ae.latent == 16 and cfg.input_ae.factor == 8
    torch.manual_seed(0)
    m = C.build("cldm", TASKS["emg2tendon"])
    u = m.unet.config
    assert (u.sample_size, u.in_channels, u.extra_in_channels, tuple(u.block_out_channels)) == (4000, 16, 16, (32, 64, 128, 256))
    sched = m.scheduler.config
    assert (sched.num_train_timesteps, sched.beta_start, sched.beta_end, sched.beta_schedule) == (1000, 1e-4, 0.02, "linear")
    with torch.no_grad():
        z = m.input_ae.encode(torch.randn(1, 16, 4000))
        assert tuple(z.shape) == (1, 16, 500)
        eps = m.unet(torch.cat([m._pad(torch.randn(1, 16, 500)), m._pad(z)], dim=1), torch.tensor([999])).sample
        assert tuple(eps.shape) == (1, 16, 504)  # 500 latent positions padded to a multiple of 8
        assert tuple(m.output_ae.decode(torch.randn(1, 16, 500)).shape) == (1, 39, 4000)


def test_pieces_overlap_and_join_without_seams():
    for length, size, ov in ((4001, 4000, 1000), (7100, 4000, 1000), (10000, 4000, 1000), (300, 64, 16), (65, 64, 16)):
        s = C.piece_starts(length, size, ov)
        assert s[0] == 0 and s[-1] + size == length
        assert all(b - a <= size - ov for a, b in zip(s, s[1:]))  # overlaps of at least `ov`
        w = C.piece_weights(s, size)
        total = torch.zeros(length, dtype=torch.float64)
        for k, a in enumerate(s):
            total[a : a + size] += w[k]
        assert total.min() > 0.4  # every sample is covered
    # pieces that give back their own input join into exactly the input
    torch.manual_seed(0)
    m = C.Cldm(3, 3, C.CldmConfig.small()).eval()
    m.sample_pieces = lambda x, generator=None: x
    x = torch.cumsum(torch.randn(2, 3, 1000), dim=-1)
    torch.testing.assert_close(m(x), x)
    torch.testing.assert_close(m(x[..., :50]), x[..., :50])
    # pieces that disagree (an offset per piece) still join continuously: no step
    # between neighbouring samples larger than the offsets' difference over the overlap
    calls = []

    def offset(x, generator=None):
        calls.append(len(x))
        return torch.zeros_like(x) + torch.arange(len(x), dtype=x.dtype)[:, None, None]

    m.sample_pieces = offset
    y = m(torch.zeros(1, 3, 1000))
    size, ov = m.cfg.sample_size, m.cfg.overlap
    k = len(C.piece_starts(1000, size, ov))
    assert calls == [k] and float(y.diff(dim=-1).abs().max()) <= 1.0 / ov + 1e-6
    assert float(y[0, 0, 0]) == 0 and float(y[0, 0, -1]) == k - 1


# ---------------------------------------------------------------------------
# the toy CLDM


def test_autoencoder_reconstructs_within_a_tenth_of_the_std(trained):
    model, losses, _ = trained
    x, y, m = toy(64, seed=1)
    with torch.no_grad():  # held-out windows, valid samples
        rec = model.output_ae.decode(model.output_ae.encode(y, m))
    mm = m[:, None, :].expand_as(y)
    err = float(((rec - y)[mm] ** 2).mean().sqrt())
    assert err < 0.1 * float(y[mm].std()), (err, float(y[mm].std()))
    assert np.mean(losses["ae-joint_angles"][-20:]) < 0.1 * np.mean(losses["ae-joint_angles"][:5])


def test_diffusion_loss_falls_and_beats_the_mean(trained):
    model, losses, _ = trained
    d = losses["diffusion"]
    assert np.isfinite(d).all() and np.mean(d[-50:]) < 0.5 * np.mean(d[:10])
    xtr, ytr, mtr = toy(1024, seed=0)
    x, y, m = toy(64, seed=1)  # held out
    mean = torch.nanmean(ytr.transpose(0, 1).reshape(2, -1), dim=1)[None, :, None]
    const = _masked_mse(mean.expand_as(y), y, m)
    model.set_sampler("ddim", 10, seed=0)
    pred = model(x)
    assert _masked_mse(pred, y, m) < 0.7 * const


def test_same_seed_same_sample_and_checkpoint_round_trip(trained, tmp_path):
    model, _, out = trained
    x, _, _ = toy(3, seed=2)
    model.set_sampler("ddim", 5, seed=7)
    a, b = model(x), model(x)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.equal(model.set_sampler(seed=8)(x), a)  # the noise matters
    model.set_sampler("ddim", 5, seed=7)
    again = C.from_description(C.describe(model))
    again.load_state_dict(model.state_dict())
    again.eval()
    assert (again.sampler, again.steps, again.seed) == ("ddim", 5, 7)
    torch.testing.assert_close(again(x), a, rtol=0, atol=0)
    # through e2t's checkpoints, when the model dispatch knows the CLDM
    from e2t.errors import TrainError
    from e2t.learn.checkpoint import load, save
    from e2t.models import describe

    try:
        describe(model)
    except (ValueError, AttributeError, KeyError):
        pytest.skip("e2t.models.describe does not dispatch the CLDM yet")
    with pytest.raises(TrainError, match="a network of 3 -> 2 channels cannot be saved as task 'emg2pose'"):
        save(model, tmp_path / "toy.pt", task_name="emg2pose")  # the toy's channels are no task's
    real = C.from_description({**C.describe(model), "in_channels": 16, "out_channels": 20})  # emg2pose's shape, untrained
    real.set_sampler("ddim", 5, seed=7)
    real.eval()
    x16 = torch.randn(2, 16, x.shape[-1], generator=torch.Generator().manual_seed(3))
    path = save(real, tmp_path / "cldm.pt", task_name="emg2pose")
    loaded, name = load(path)
    assert name == "emg2pose"
    torch.testing.assert_close(loaded(x16), real(x16), rtol=0, atol=0)


def test_ddpm_chain_is_seeded():
    # the full chain, with fresh noise at every step, on a model of 50 timesteps (untrained)
    import dataclasses

    torch.manual_seed(0)
    m = C.Cldm(3, 2, dataclasses.replace(C.CldmConfig.small(), timesteps=50)).eval()
    x = toy(2, seed=4)[0]
    m.set_sampler("ddpm", seed=3)
    calls = []
    m.unet.register_forward_hook(lambda *a: calls.append(1))
    a = m(x)
    assert len(calls) == 50  # every timestep
    torch.testing.assert_close(m(x), a, rtol=0, atol=0)
    assert not torch.equal(m.set_sampler("ddpm", seed=4)(x), a)
    assert not torch.equal(m.set_sampler("ddim", 50, seed=3)(x), a)  # DDIM (eta 0) is another sampler


def test_stages_resume_from_out_dir(trained):
    model, _, out = trained
    assert sorted(p.name for p in out.iterdir()) == ["ae-emg-cldm-small.pt", "ae-joint_angles-cldm-small.pt", "cldm-small-emg2pose.pt"]
    torch.manual_seed(1)
    fresh = C.Cldm(3, 2, C.CldmConfig.small())
    said = []
    losses = S.fit_loaders(fresh, TOY, _loader(32), out, network="cldm-small", ae_steps=1, diffusion_steps=1, progress=False, log=said.append)
    assert losses == {} and all("reusing" in s for s in said) and len(said) == 3  # every stage reused, none trained
    for k, v in model.state_dict().items():
        torch.testing.assert_close(fresh.state_dict()[k], v, rtol=0, atol=0)
    # a stage file of another configuration is refused, by name
    from e2t.errors import TrainError

    other = C.Cldm(3, 2, C.CldmConfig(sample_size=64, overlap=16, unet_channels=(16, 32), input_ae=AutoencoderConfig(channels=(8, 16), latent=4, groups=4),
                                      output_ae=AutoencoderConfig.small()))  # fmt: skip
    with pytest.raises(TrainError, match="ae-emg-cldm-small.pt"):
        S.fit_loaders(other, TOY, _loader(32), out, network="cldm-small", ae_steps=1, diffusion_steps=1, progress=False, log=lambda m: None)


def test_autoencoder_ignores_samples_outside_the_mask():
    torch.manual_seed(0)
    ae = Autoencoder1d(2, AutoencoderConfig.small())
    x, y, m = toy(8, seed=3)
    ae.fit_statistics([{"x": y, "m": m}], "m")
    valid = y.transpose(0, 1)[:, m]  # (2, valid samples)
    torch.testing.assert_close(ae.shift, valid.mean(dim=1))
    torch.testing.assert_close(ae.scale, valid.std(dim=1, unbiased=False))
    torch.manual_seed(1)
    a = ae.loss(y, m)[1]
    y2 = y.clone()
    y2[~m[:, None, :].expand_as(y2)] = 1e6  # whatever lies outside the mask
    torch.manual_seed(1)
    torch.testing.assert_close(ae.loss(y2, m)[1], a)


# ---------------------------------------------------------------------------
# the sampler against oracles (no training): what an exact UNet would predict


class _Oracle(torch.nn.Module):
    """A stand-in UNet predicting, for a noisy latent z_t, the scheduler's target
    (noise or v) of the clean latent `x0(z_t, a)` (a function of the noisy latent and
    alpha-bar of the timestep). Records what it was shown."""

    def __init__(self, model, x0_of):
        super().__init__()
        self.ac, self.pred, self.x0_of, self.latent = model.scheduler.alphas_cumprod, model.cfg.prediction, x0_of, model.cfg.output_ae.latent
        self.seen = []

    def forward(self, inp, t):
        import types

        z = inp[:, : self.latent]
        a = self.ac[t].to(z.dtype)[:, None, None]
        x0 = self.x0_of(z, a)
        eps = (z - a.sqrt() * x0) / (1 - a).sqrt()
        self.seen.append((int(t[0]), z.clone()))
        out = eps if self.pred == "epsilon" else a.sqrt() * eps - (1 - a).sqrt() * x0
        return types.SimpleNamespace(sample=out)


def _oracle_model(prediction, **kw):
    import dataclasses

    torch.manual_seed(0)
    return C.Cldm(3, 2, dataclasses.replace(C.CldmConfig.small(), prediction=prediction, **kw)).eval()


@pytest.mark.parametrize("prediction", ["v_prediction", "epsilon"])
@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_sampler_recovers_a_known_latent_from_the_exact_prediction(prediction, sampler):
    m = _oracle_model(prediction)
    lz, padded = 30, 32  # two padded positions, as 500 -> 504
    g = torch.Generator().manual_seed(1)
    x0 = torch.randn(3, m.cfg.output_ae.latent, padded, generator=g).clamp(-3, 3)
    x0[..., lz:] = 0  # the padding is zeros in training
    m.unet = _Oracle(m, lambda z, a: x0)
    m.set_sampler(sampler, 7)
    c = torch.zeros(3, m.cfg.input_ae.latent, padded)
    z = m.reverse(c, lz, torch.Generator().manual_seed(2))
    torch.testing.assert_close(z, x0[..., :lz], atol=1e-4, rtol=0)
    assert len(m.unet.seen) == (7 if sampler == "ddim" else m.cfg.timesteps)
    # the padded positions shown to the UNet after the first step: the starting noise at
    # each step's noise level (as training shows them), not whatever the chain made
    t0, z0 = m.unet.seen[0]
    pad0 = z0[..., lz:]
    for t, zt in m.unet.seen[1:]:
        torch.testing.assert_close(zt[..., lz:], pad0 * float((1 - m.scheduler.alphas_cumprod[t]).sqrt()), atol=1e-6, rtol=0)
    # the clean estimate is clipped: a latent beyond `clip` comes back at the bound
    m.unet = _Oracle(m, lambda z, a: torch.full_like(z, 10.0))
    assert float(m.reverse(c, lz, torch.Generator().manual_seed(2)).max()) <= m.cfg.clip + 1e-5


@pytest.mark.parametrize("prediction", ["v_prediction", "epsilon"])
@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_sampler_draws_a_two_point_distribution_in_its_proportions(prediction, sampler):
    # x0 = +1 with probability 0.8, -1 otherwise, each latent value independently: the
    # exact posterior mean is tanh(sqrt(a) z / (1 - a) + atanh(0.6)); a sampler that
    # follows it must land on +-1 with 80% at +1
    m = _oracle_model(prediction)
    m.unet = _Oracle(m, lambda z, a: torch.tanh(a.sqrt() * z / (1 - a) + math.atanh(0.6)))
    m.set_sampler(sampler, 50)
    c = torch.zeros(64, m.cfg.input_ae.latent, 32)
    z = m.reverse(c, 32, torch.Generator().manual_seed(3))
    assert float((z.abs() - 1).abs().max()) < 1e-3
    share = float((z > 0).double().mean())  # 8,192 values: the sampling error's std is 0.0044
    assert abs(share - 0.8) < 0.02, share


def test_unet_uses_every_skip_and_old_descriptions_keep_their_unet():
    torch.manual_seed(0)
    m = C.build("cldm", TASKS["emg2tendon"])
    assert len(m.unet.up_blocks) == len(m.unet.down_blocks) == 4
    seen = []
    for b in m.unet.up_blocks:
        b.register_forward_hook(lambda mod, args, kwargs, out: seen.append(tuple(kwargs["res_hidden_states_tuple"][0].shape[1:])), with_kwargs=True)
    with torch.no_grad():
        y = m.unet(torch.randn(1, 32, 504), torch.tensor([10])).sample
    assert tuple(y.shape) == (1, 16, 504)
    assert seen == [(256, 63), (128, 126), (64, 252), (32, 504)]  # the finest skip (down block 0's, full length) is used
    old = C.describe(m)
    for k in ("full_up", "clip", "renoise_pad", "samples"):
        del old["config"][k]
    o = C.from_description(old)  # a checkpoint of before: one up block fewer, its sampler
    assert len(o.unet.up_blocks) == 3 and (o.cfg.clip, o.cfg.renoise_pad, o.samples) == (None, False, 1)


def test_mean_of_k_samples():
    m = _oracle_model("v_prediction")
    calls = []

    def reverse(c, lz, generator=None):
        calls.append(len(c))
        return torch.arange(len(c), dtype=c.dtype)[:, None, None].expand(len(c), m.cfg.output_ae.latent, lz)

    m.reverse = reverse
    m.output_ae.decode = lambda z: z[:, :1].repeat_interleave(m.cfg.output_ae.factor, dim=-1).expand(-1, 2, -1)
    m.set_sampler("ddim", 2, samples=3)
    y = m(torch.zeros(2, 3, m.cfg.sample_size))
    assert calls == [6]  # 2 pieces x 3 samples in one batch
    torch.testing.assert_close(y[:, 0, 0], torch.tensor([1.0, 4.0]))  # means of samples (0, 1, 2) and (3, 4, 5)
    with pytest.raises(ValueError, match="samples"):
        m.set_sampler(samples=0)
    assert C.from_description(C.describe(m)).samples == 3


class _Jittered(_Windows):
    """Toy windows with a loader's epoch interface: records the epochs it was set to."""

    jitter = True

    def __init__(self, *a):
        super().__init__(*a)
        self.epoch, self.epochs = 0, []

    def set_epoch(self, epoch):
        self.epoch = epoch
        self.epochs.append(epoch)


def test_stages_validate_stop_early_keep_the_best_and_set_epochs():
    torch.manual_seed(0)
    model = C.Cldm(3, 2, C.CldmConfig.small())
    ds = _Jittered(*toy(64, seed=5))
    said = []
    S.fit_loaders(model, TOY, S.window_loader(ds, 32, seed=0), None, network="cldm-small", lr=3e-3, progress=False, log=said.append,
                  val_loader=S.window_loader(_Windows(*toy(32, seed=6)), 32, shuffle=False), max_epochs=3)  # fmt: skip
    assert 1 in ds.epochs and 2 in ds.epochs  # new offsets each epoch
    rep = model.stage_report
    for k in ("ae-emg", "ae-joint_angles", "diffusion"):
        assert rep[k]["validated"] and rep[k]["validations"] == 3 and len(rep[k]["history"]) == 3
        assert rep[k]["val_loss"] == min(h["val_loss"] for h in rep[k]["history"])  # the best kept
    assert all(-10 < h["r2"] <= 1 for h in rep["ae-joint_angles"]["history"])
    assert any("reconstruction R^2" in s and "joint_angles" in s for s in said)
    # the kept autoencoder is the best epoch's: its validation R^2 recomputed equals the report's
    sums: dict = {}
    with torch.no_grad():
        for b in S.window_loader(_Windows(*toy(32, seed=6)), 32, shuffle=False):
            S.add_sums(sums, S.reconstruction_sums(model.output_ae, b["joint_angles"], b["no_ik_failure"]))
    assert abs(S.reconstruction_r2(sums) - rep["ae-joint_angles"]["r2"]) < 1e-6


def _latent_toy(n, g):
    """A condition that determines the target exactly: the clean latent is the
    conditioning latent with its channels rotated by one (unit variance; the mean
    predictor's squared error is 1)."""
    c = torch.randn(n, 4, 16, generator=g)
    return c, c.roll(1, dims=1)


def test_trained_sampler_recovers_a_target_the_condition_determines():
    # the same tiny UNet and budget (150 Adam steps of 32 latents) for each target, then
    # DDIM 10 steps: v recovers the target (measured 0.075, the mean predictor 1.0),
    # epsilon, whose clean estimate at high noise divides its error by sqrt(alpha-bar)
    # (0.006 at t = 999), does not at this budget (measured 1.04; docs/notes/cldm-sampler.md)
    import dataclasses

    err = {}
    for pred in ("v_prediction", "epsilon"):
        torch.manual_seed(0)
        m = C.Cldm(3, 2, dataclasses.replace(C.CldmConfig.small(), prediction=pred))
        opt = torch.optim.Adam(m.unet.parameters(), lr=3e-3)
        g = torch.Generator().manual_seed(0)
        for _ in range(150):
            c, z0 = _latent_toy(32, g)
            loss = m.latent_loss(c, z0, 16)
            opt.zero_grad()
            loss.backward()
            opt.step()
        m.eval().set_sampler("ddim", 10)
        c, z0 = _latent_toy(256, torch.Generator().manual_seed(9))  # held out
        err[pred] = float(((m.reverse(c, 16, torch.Generator().manual_seed(1)) - z0) ** 2).mean())
    assert err["v_prediction"] < 0.15, err
    assert err["v_prediction"] < 0.25 * err["epsilon"], err
