"""Policy: decode + unnormalise chain, batching, refusals."""
import numpy as np
import pytest
from flax import nnx

from oat_jax import actions as A
from oat_jax import text
from oat_jax.models import vla as vla_lib
from oat_jax.policy import Policy

INSTR = ["pick up the red cube", "put the ball in the tray"]


@pytest.fixture(scope="module")
def setup():
    tok = text.Tokenizer.train_local(INSTR)
    cfg = vla_lib.VLAConfig(vision="vit-tiny-test", image_size=64, llm="llama-tiny-test",
                            vocab_size=-(-tok.vocab_size // 64) * 64, visual_tokenizer="oat",
                            dtype="float32")
    rng = np.random.default_rng(0)
    stats = A.compute_norm_stats(rng.normal(size=(500, 7)) * [0.1, 0.2, 0.3, 0, 0, 0.5, 1])
    model = vla_lib.build_vla(cfg, seed=2)
    policy = Policy(model, tok, stats, prompt_len=32)
    b = 3
    inputs = dict(
        images=rng.integers(0, 256, size=(b, 64, 64, 3)).astype(np.uint8),
        object_masks=rng.dirichlet(np.ones(7), size=(b, 64)).transpose(0, 2, 1).astype(np.float32),
        gripper_kp=rng.uniform(0, 64, size=(b, 2)).astype(np.float32),
        gripper_valid=np.array([True, False, True]))
    return tok, cfg, stats, model, policy, inputs


def test_actions_are_unnormalised_decoded_greedy_tokens(setup):
    tok, cfg, stats, model, policy, x = setup
    instr = [INSTR[0], INSTR[1], INSTR[0]]
    acts = policy(x["images"], instr, x["object_masks"], x["gripper_kp"], x["gripper_valid"])
    assert acts.shape == (3, 7) and acts.dtype == np.float32
    ids, mask = policy.prompt_tokens(instr)
    gen = np.asarray(nnx.jit(lambda m: m.generate(
        x["images"], ids, mask, tok.action_tokenizer, x["object_masks"], x["gripper_kp"],
        x["gripper_valid"]))(model))
    # Independent float64 chain: OpenVLA's bin centres, then predict_action's unnormalisation.
    bins = np.linspace(-1, 1, 256)
    centers = (bins[:-1] + bins[1:]) / 2
    norm = centers[np.clip(tok.action_tokenizer.vocab_size - gen - 1, 0, 254)]
    want = np.where(stats.mask, 0.5 * (norm + 1) * (stats.q99 - stats.q01) + stats.q01, norm)
    np.testing.assert_allclose(acts, want, rtol=1e-5, atol=1e-6)


def test_batch_equals_single_calls(setup):
    tok, cfg, stats, model, policy, x = setup
    batch = policy(x["images"], INSTR[0], x["object_masks"], x["gripper_kp"], x["gripper_valid"])
    for i in range(3):
        one = policy.act(x["images"][i], INSTR[0], object_masks=x["object_masks"][i],
                         gripper_kp=x["gripper_kp"][i], gripper_valid=x["gripper_valid"][i])
        np.testing.assert_allclose(one, batch[i], rtol=1e-5, atol=1e-6)


def test_refusals(setup):
    tok, cfg, stats, model, policy, x = setup
    with pytest.raises(ValueError, match="norm statistics"):
        Policy(model, tok, None)
    with pytest.raises(ValueError, match="object masks"):
        policy(x["images"], INSTR[0])
    with pytest.raises(ValueError, match=r"uint8 \(B, 64, 64, 3\)"):
        policy(x["images"][:, :32], INSTR[0], x["object_masks"], x["gripper_kp"],
               x["gripper_valid"])
    with pytest.raises(ValueError, match="2 instructions for 3 images"):
        policy(x["images"], INSTR, x["object_masks"], x["gripper_kp"], x["gripper_valid"])


def test_shared_backbone_equals_labels_from_its_own_features(setup):
    """Heads on the VLA's own ViT features (one ViT pass) give the actions of the same
    policy fed the masks / keypoint those heads compute from `model.featurizer(images)`."""
    import jax.numpy as jnp
    from oat_jax import annotate
    from oat_jax.models import gripper as G
    from oat_jax.models import slots as S
    tok, cfg, stats, model, policy, x = setup
    fc = cfg.featurizer
    k = fc.grid[0] * fc.grid[1]
    obj = S.ObjectModel(S.object_model_config("tiny-test", n_slots=cfg.n_slots),
                        feature_dim=fc.width, target_dim=fc.width, num_patches=k,
                        rngs=nnx.Rngs(3))
    grip = G.GripperDetector(G.gripper_config("tiny-test", threshold=0.0), patch_size=fc.patch_size,
                             feature_dim=fc.width, rngs=nnx.Rngs(4))
    shared = Policy(model, tok, stats, annotate_features=annotate.shared_backbone(obj, grip),
                    prompt_len=32)
    got = shared(x["images"], INSTR[0])
    feats = model.featurizer(jnp.asarray(x["images"]))
    out = annotate.annotate_features(obj, grip, feats, feats, jnp.asarray(x["images"]))
    assert out["masks"].shape == (3, cfg.n_slots, k)
    want = policy(x["images"], INSTR[0], np.asarray(out["masks"]), np.asarray(out["keypoint"]),
                  np.asarray(out["valid"]))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="not both"):
        Policy(model, tok, stats, annotate=lambda im: None,
               annotate_features=annotate.shared_backbone(obj, grip))
