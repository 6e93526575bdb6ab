"""The rollout engine against transformers' ``generate`` and our own teacher-forced forward, tiny random checkpoint."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from affgrasp_jax.config import ConfigError, preset
from affgrasp_jax.models import lora
from affgrasp_jax.models.qwen2_5_vl import Qwen2_5_VLForConditionalGeneration, forward, prepare_inputs
from affgrasp_jax.models.qwen2_5_vl.rollout import RolloutEngine, SamplerConfig
from affgrasp_jax.models.qwen2_5_vl.sampling import draw_from, sample_step, truncate_logits
from tests.helpers.tiny_qwen import tiny_qwen_config

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

IMAGE, VISION_START, VISION_END, PAD = 100, 98, 99, 0
GRIDS = [(1, 4, 4), (1, 4, 8), (1, 4, 4)]
# transformers' generate draws vision tokens too: the parity tests compare without suppressing them
BASE = SamplerConfig(
    max_new_tokens=10, pad_token_id=PAD, stop_token_ids=(), prompt_buckets=(16, 32, 48), suppress_vision_tokens=False
)
STOPS = tuple(range(110, 128))  # about one token in seven stops a row: some rows stop early, some never


def hf_model():
    torch.manual_seed(3)
    config = tiny_qwen_config(tie=False, image=IMAGE, vision_start=VISION_START, vision_end=VISION_END)
    return transformers.Qwen2_5_VLForConditionalGeneration(config).eval()


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """(torch model, our model, graphdef, state) of one tiny random checkpoint."""
    torch_model = hf_model()
    folder = tmp_path_factory.mktemp("sampling")
    torch_model.save_pretrained(folder)
    ours = Qwen2_5_VLForConditionalGeneration.from_pretrained(folder)
    graphdef, state = nnx.split(ours)
    return torch_model, ours, graphdef, state


@pytest.fixture(scope="module")
def batch():
    """Three left-padded prompts of different lengths, one image each (different grids)."""
    texts = [(3, 4), (5, 6, 7, 8, 9, 10), (11,)]
    rows = [
        list(a) + [VISION_START] + [IMAGE] * (h * w // 4) + [VISION_END] + [12, 13]
        for a, (_, h, w) in zip(texts, GRIDS)
    ]
    width = max(map(len, rows))
    ids = np.full((len(rows), width), PAD, np.int64)
    mask = np.zeros_like(ids)
    for i, row in enumerate(rows):
        ids[i, width - len(row) :], mask[i, width - len(row) :] = row, 1
    pixels = np.random.RandomState(0).randn(sum(h * w for _, h, w in GRIDS), 3 * 2 * 14 * 14).astype(np.float32)
    return {"input_ids": ids, "attention_mask": mask, "pixel_values": pixels, "image_grid_thw": np.asarray(GRIDS)}


def hf_generate(torch_model, batch, max_new, eos):
    with torch.no_grad():
        out = torch_model.generate(
            input_ids=torch.tensor(batch["input_ids"]),
            attention_mask=torch.tensor(batch["attention_mask"]),
            pixel_values=torch.tensor(batch["pixel_values"]),
            image_grid_thw=torch.tensor(batch["image_grid_thw"]),
            mm_token_type_ids=torch.tensor((batch["input_ids"] == IMAGE).astype(np.int64)),
            do_sample=False,
            max_new_tokens=max_new,
            min_new_tokens=0,
            eos_token_id=eos,
            pad_token_id=PAD,
        )
    new = out[:, batch["input_ids"].shape[1] :].numpy()
    return np.pad(new, ((0, 0), (0, max_new - new.shape[1])), constant_values=PAD)


def run(engine, state, batch, **kw):
    with jax.default_matmul_precision("highest"):
        return engine.generate(
            state, batch["input_ids"], batch["attention_mask"], batch["pixel_values"], batch["image_grid_thw"], **kw
        )


def test_greedy_equals_transformers_generate(models, batch):
    torch_model, ours, graphdef, state = models
    cfg = dataclasses.replace(BASE, temperature=0.0)
    free = run(RolloutEngine(graphdef, ours.config, cfg), state, batch)
    ref = hf_generate(torch_model, batch, cfg.max_new_tokens, eos=[127])  # 127 is never drawn below
    assert not np.isin(ref, 127).any()
    np.testing.assert_array_equal(np.asarray(free.completion_ids), ref)
    assert (np.asarray(free.lengths) == cfg.max_new_tokens).all()
    # a stop token drawn mid-way by row 0: ours and transformers stop that row there and pad it
    stop = int(free.completion_ids[0, 3])
    stopped = run(RolloutEngine(graphdef, ours.config, dataclasses.replace(cfg, stop_token_ids=(stop,))), state, batch)
    ref = hf_generate(torch_model, batch, cfg.max_new_tokens, eos=[stop])
    np.testing.assert_array_equal(np.asarray(stopped.completion_ids), ref)
    assert int(stopped.lengths[0]) <= 4


@pytest.fixture(scope="module")
def sampled(models, batch):
    """A tempered, truncated group rollout (G = 2) that stops at ``STOPS``, and its engine."""
    _, ours, graphdef, state = models
    cfg = dataclasses.replace(BASE, temperature=0.7, top_k=40, top_p=0.95, group_size=2, stop_token_ids=STOPS)
    engine = RolloutEngine(graphdef, ours.config, cfg)
    keys = engine.row_keys(jax.random.key(7), len(batch["input_ids"]))
    return engine, keys, run(engine, state, batch, keys=keys)


def repeat_images(batch, group):
    """Pixels and grids of each prompt's image repeated ``group`` times, in row order."""
    sizes = [h * w for _, h, w in GRIDS]
    blocks = np.split(batch["pixel_values"], np.cumsum(sizes)[:-1])
    return np.concatenate([b for b in blocks for _ in range(group)]), np.repeat(batch["image_grid_thw"], group, axis=0)


def test_logprobs_equal_teacher_forced_forward(models, batch, sampled):
    _, ours, graphdef, state = models
    engine, _, out = sampled
    temperature = engine.config.temperature
    ids = np.concatenate([np.asarray(out.prompt_ids), np.asarray(out.completion_ids)], 1)
    mask = np.concatenate([np.asarray(out.prompt_mask), np.asarray(out.completion_mask)], 1)
    pixels, grids = repeat_images(batch, engine.config.group_size)
    prepared = prepare_inputs(ours.config, ids, mask, grids)
    with jax.default_matmul_precision("highest"):
        logits = forward(
            graphdef,
            state,
            input_ids=jnp.asarray(ids),
            attention_mask=jnp.asarray(mask),
            pixel_values=jnp.asarray(pixels),
            position_ids=prepared["position_ids"],
            vision_layout=prepared["vision_layout"],
        ).logits
    s, n = out.prompt_ids.shape[1], out.completion_ids.shape[1]
    logp = jax.nn.log_softmax(np.asarray(logits)[:, s - 1 : s - 1 + n] / temperature, axis=-1)
    teacher = np.take_along_axis(np.asarray(logp), np.asarray(out.completion_ids)[..., None], axis=-1)[..., 0]
    valid = np.asarray(out.completion_mask).astype(bool)
    diff = float(np.abs(teacher - np.asarray(out.logprobs))[valid].max())
    print(f"rollout vs teacher-forced log-probs: max abs diff {diff:.2e} over {valid.sum()} tokens")
    assert diff <= 1e-4
    assert (np.asarray(out.logprobs)[~valid] == 0).all()


def test_rows_stop_at_their_stop_token_and_are_padded(sampled):
    engine, _, out = sampled
    ids, mask, lengths = np.asarray(out.completion_ids), np.asarray(out.completion_mask), np.asarray(out.lengths)
    n = engine.config.max_new_tokens
    assert ((lengths < n).any()) and (lengths >= 1).all()
    for row, m, length in zip(ids, mask, lengths):
        stops = np.flatnonzero(np.isin(row[:length], STOPS))
        if length < n:
            assert stops.tolist() == [length - 1]  # the stop token is the last one kept, and the only one
        else:
            assert len(stops) <= 1 and (len(stops) == 0 or stops[0] == n - 1)
        assert m[:length].all() and not m[length:].any()
        assert (row[length:] == PAD).all()
    assert int(out.decode_steps) == max(lengths.max(), 1)


def test_prefix_shared_group_equals_repeated_prompts(models, batch, sampled):
    _, ours, graphdef, state = models
    engine, keys, shared = sampled
    group = engine.config.group_size
    naive_engine = RolloutEngine(graphdef, ours.config, dataclasses.replace(engine.config, group_size=1))
    pixels, grids = repeat_images(batch, group)
    repeated = {
        "input_ids": np.repeat(batch["input_ids"], group, 0),
        "attention_mask": np.repeat(batch["attention_mask"], group, 0),
        "pixel_values": pixels,
        "image_grid_thw": grids,
    }
    naive = run(naive_engine, state, repeated, keys=keys)
    np.testing.assert_array_equal(np.asarray(naive.completion_ids), np.asarray(shared.completion_ids))
    np.testing.assert_array_equal(np.asarray(naive.completion_mask), np.asarray(shared.completion_mask))
    np.testing.assert_allclose(np.asarray(naive.logprobs), np.asarray(shared.logprobs), atol=1e-5)
    # different keys give different samples (the comparison above is not trivially true)
    other = run(
        naive_engine, state, repeated, keys=naive_engine.row_keys(jax.random.key(8), len(repeated["input_ids"]))
    )
    assert (np.asarray(other.completion_ids) != np.asarray(shared.completion_ids)).any()


def test_bfloat16_group_rollout_runs_and_agrees_with_float32(models, batch, tmp_path):
    torch_model, _, _, _ = models
    torch_model.save_pretrained(tmp_path)
    half = Qwen2_5_VLForConditionalGeneration.from_pretrained(tmp_path, dtype="bfloat16")
    graphdef, state = nnx.split(half)
    engine = RolloutEngine(graphdef, half.config, dataclasses.replace(BASE, temperature=0.0, group_size=2))
    out = run(engine, state, batch)
    want = hf_generate(torch_model, batch, BASE.max_new_tokens, eos=[])
    assert out.completion_ids.shape == (6, BASE.max_new_tokens) and np.isfinite(np.asarray(out.logprobs)).all()
    # bfloat16 rounding may flip a near tie late in a row; the first tokens agree with float32 torch
    np.testing.assert_array_equal(np.asarray(out.completion_ids)[::2, :2], want[:, :2])


def test_lora_policy_rolls_out_from_its_split_state(models, batch, tmp_path):
    """GRPO samples from (adapters, frozen base): equal to the merged model, and to the base with adapters zeroed."""
    torch_model, ours, graphdef, state = models
    torch_model.save_pretrained(tmp_path)
    adapted = Qwen2_5_VLForConditionalGeneration.from_pretrained(tmp_path)
    lora.apply_lora(
        adapted, lora.LoraConfig(rank=4, target=r"^model/layers/.*(q_proj|v_proj|down_proj)$"), rngs=nnx.Rngs(1)
    )
    rng = np.random.RandomState(2)
    for _, layer in lora.lora_layers(adapted):  # trained-looking adapters: B is no longer zero
        layer.lora_b.set_value(jnp.asarray(rng.randn(*layer.lora_b.get_value().shape) * 0.5, jnp.float32))
    lora_graphdef, adapters, rest = nnx.split(adapted, lora.LoRAParam, ...)
    cfg = dataclasses.replace(BASE, temperature=1.0, group_size=2)
    engine = RolloutEngine(lora_graphdef, adapted.config, cfg)
    keys = engine.row_keys(jax.random.key(5), len(batch["input_ids"]))
    policy = run(engine, (adapters, rest), batch, keys=keys)

    base = run(RolloutEngine(graphdef, ours.config, cfg), state, batch, keys=keys)
    reference = run(engine, (lora.without_adapters(adapters), rest), batch, keys=keys)
    np.testing.assert_array_equal(np.asarray(reference.completion_ids), np.asarray(base.completion_ids))
    np.testing.assert_allclose(np.asarray(reference.logprobs), np.asarray(base.logprobs), atol=1e-5)
    assert (np.asarray(policy.completion_ids) != np.asarray(base.completion_ids)).any()  # the adapters do act

    lora.merge(adapted)  # folds the adapters into the kernels the split state shares
    merged_graphdef, merged = nnx.split(adapted)
    folded = run(RolloutEngine(merged_graphdef, adapted.config, cfg), merged, batch, keys=keys)
    np.testing.assert_array_equal(np.asarray(folded.completion_ids), np.asarray(policy.completion_ids))
    np.testing.assert_allclose(np.asarray(folded.logprobs), np.asarray(policy.logprobs), atol=1e-4)


def test_compilations_bounded_by_buckets(models):
    _, ours, graphdef, state = models
    engine = RolloutEngine(graphdef, ours.config, dataclasses.replace(BASE, max_new_tokens=3, temperature=0.0))
    rng = np.random.RandomState(1)
    for length in (5, 9, 16):  # one bucket (16): one prefill + one decode program
        engine.generate(state, rng.randint(2, 90, (2, length)))
    assert engine.num_compilations == 2
    engine.generate(state, rng.randint(2, 90, (2, 20)))  # the next bucket (32) compiles once more each
    engine.generate(state, rng.randint(2, 90, (2, 30)))
    assert engine.num_compilations == 4


def test_vision_tokens_are_never_drawn_but_keep_their_log_probs():
    vision = (98, 99, 100, 101)
    logits = jnp.zeros((4000, 128)).at[:, 100].set(3.0)  # the image-pad token is the most likely by far
    keys = jax.random.split(jax.random.key(2), 4000)
    tokens, logprobs = sample_step(logits, keys, jnp.asarray(0), BASE, vision)
    assert not np.isin(np.asarray(tokens), vision).any()
    np.testing.assert_allclose(np.asarray(logprobs), np.asarray(jax.nn.log_softmax(logits)[0, 0]), rtol=1e-6)
    greedy = dataclasses.replace(BASE, temperature=0.0)
    picked, _ = sample_step(logits.at[:, 7].set(1.0), keys[:4], jnp.asarray(0), greedy, vision)
    assert (np.asarray(picked) == 7).all()  # the best token that is not a vision token


def test_the_engine_suppresses_the_models_vision_tokens(models, batch):
    _, ours, graphdef, state = models
    cfg = dataclasses.replace(BASE, temperature=3.0, group_size=8, suppress_vision_tokens=True)
    engine = RolloutEngine(graphdef, ours.config, cfg)
    assert engine.suppressed == (VISION_START, VISION_END, IMAGE, 101)
    out = run(engine, state, batch, key=jax.random.key(5))
    # 240 near-uniform draws over 128 tokens: without suppression about 7 would be vision tokens
    assert not np.isin(np.asarray(out.completion_ids), engine.suppressed).any()


def test_truncation_keeps_top_k_and_the_nucleus():
    logits = jnp.log(jnp.asarray([[0.05, 0.5, 0.15, 0.3]]))

    def finite(x):
        return np.isfinite(np.asarray(x))[0].tolist()

    assert finite(truncate_logits(logits, 2, 1.0)) == [False, True, False, True]
    assert finite(truncate_logits(logits, 0, 0.7)) == [False, True, False, True]  # 0.5 + 0.3 reaches 0.7
    assert finite(truncate_logits(logits, 0, 0.81)) == [False, True, True, True]
    assert finite(truncate_logits(logits, 0, 0.4)) == [False, True, False, False]


def test_draws_follow_the_distribution_and_skip_zero_probability_tokens():
    probs = jnp.asarray([0.1, 0.0, 0.6, 0.3, 0.0])
    n = 20000
    tokens = np.asarray(draw_from(jnp.broadcast_to(probs, (n, 5)), jax.random.split(jax.random.key(0), n)))
    freq = np.bincount(tokens, minlength=5) / n
    assert freq[1] == 0 and freq[4] == 0
    np.testing.assert_allclose(freq, np.asarray(probs), atol=0.015)


def test_draws_over_many_blocks_follow_the_distribution():
    # 1000 tokens: blocks of 128 with a padded last block; zero weights at block edges and the end
    weights = np.zeros(1000, np.float32)
    weights[[0, 127, 128, 300, 640, 767, 999]] = [2, 1, 3, 0.5, 1.5, 1, 1]
    weights[[129, 768, 998]] = 0
    n = 40000
    tokens = np.asarray(
        draw_from(jnp.broadcast_to(jnp.asarray(weights), (n, 1000)), jax.random.split(jax.random.key(1), n))
    )
    freq = np.bincount(tokens, minlength=1000) / n
    assert set(np.flatnonzero(freq)) <= set(np.flatnonzero(weights))
    np.testing.assert_allclose(freq, weights / weights.sum(), atol=0.01)


def test_text_is_decoded_up_to_the_length(models):
    _, ours, graphdef, state = models

    class Digits:  # the engine only calls batch_decode on the kept tokens
        def batch_decode(self, rows, skip_special_tokens):
            return [" ".join(map(str, r)) for r in rows]

    stop_engine = RolloutEngine(graphdef, ours.config, dataclasses.replace(BASE, max_new_tokens=3, temperature=0.0))
    out = stop_engine.generate(state, np.asarray([[3, 4, 5, 6, 7]]), tokenizer=Digits())
    assert out.text == [" ".join(map(str, np.asarray(out.completion_ids)[0, : int(out.lengths[0])]))]


def test_bad_inputs_are_clear_errors(models):
    _, ours, graphdef, state = models
    engine = RolloutEngine(graphdef, ours.config, dataclasses.replace(BASE, group_size=2))
    with pytest.raises(ValueError, match="exceeds the largest prompt bucket 48"):
        engine.generate(state, np.ones((1, 49), np.int64))
    with pytest.raises(ValueError, match="row 1 is not left-padded"):
        engine.generate(state, np.ones((2, 4), np.int64), np.asarray([[1, 1, 1, 1], [1, 1, 1, 0]]))
    with pytest.raises(ValueError, match="needs a PRNG key"):  # no silent fixed key when sampling
        engine.generate(state, np.ones((2, 4), np.int64))
    with pytest.raises(ValueError, match="keys hold 3 rows"):
        engine.generate(state, np.ones((2, 4), np.int64), keys=jax.random.split(jax.random.key(0), 3))
    with pytest.raises(ConfigError, match="top_p"):
        SamplerConfig(top_p=0.0)
    with pytest.raises(ConfigError, match="prompt_buckets"):
        SamplerConfig(prompt_buckets=(64, 32))


def test_presets():
    grpo = preset(SamplerConfig, "grpo")
    assert (grpo.temperature, grpo.top_p, grpo.top_k, grpo.group_size) == (1.0, 1.0, 0, 8)
    greedy = preset(SamplerConfig, "greedy")
    assert greedy.greedy and greedy.logprob_temperature == 1.0 and greedy.group_size == 1
