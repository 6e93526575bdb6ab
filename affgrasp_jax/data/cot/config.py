"""The configs of ``affgrasp data cot``: which data, which generator, how hard to try."""

from __future__ import annotations

import dataclasses
from typing import Literal
from urllib.parse import urlparse

from affgrasp_jax.config import ConfigError, register_preset
from affgrasp_jax.data.config import DataConfig

BackendName = Literal["template", "endpoint", "qwen"]
TemplateStyle = Literal["full", "brief"]  # how the template backend words its reasoning


@dataclasses.dataclass(frozen=True)
class EndpointConfig:
    """An OpenAI-compatible chat endpoint (vLLM, SGLang, llama.cpp, a hosted API).

    Requests go to ``base_url`` + ``/chat/completions`` (so ``base_url`` ends in ``/v1``), with
    the bearer key read from the environment variable ``api_key_env`` (none is sent when the
    variable is unset or ``api_key_env`` is empty). A request that times out after ``timeout_s``,
    cannot connect, or is answered 408, 429, 5xx or with a body that is not a chat completion is
    tried again up to ``retries`` times, waiting ``backoff_s`` doubled at each try (at most
    ``backoff_max_s``); other 4xx answers stop the run at once.
    """

    base_url: str = "http://localhost:8000/v1"
    model: str = ""
    api_key_env: str = "OPENAI_API_KEY"
    timeout_s: float = 120.0
    retries: int = 3
    backoff_s: float = 1.0
    backoff_max_s: float = 30.0
    max_tokens: int = 1024
    temperature: float = 0.7

    def check(self) -> None:
        """``ConfigError`` naming the first unusable field."""
        url = urlparse(self.base_url)
        if url.scheme not in ("http", "https") or not url.netloc:
            raise ConfigError(
                f"endpoint.base_url must be an http(s) URL such as http://localhost:8000/v1, got {self.base_url!r}"
            )
        if not self.model:
            raise ConfigError("endpoint.model is empty: name the model the endpoint serves (endpoint.model=...)")
        if self.timeout_s <= 0 or self.backoff_s < 0 or self.backoff_max_s < 0:
            raise ConfigError(
                f"endpoint.timeout_s must be > 0 and the backoffs >= 0, got {self.timeout_s}, "
                f"{self.backoff_s}, {self.backoff_max_s}"
            )
        if self.retries < 0 or self.max_tokens < 1:
            raise ConfigError(
                f"endpoint.retries must be >= 0 and max_tokens >= 1, got {self.retries}, {self.max_tokens}"
            )


@dataclasses.dataclass(frozen=True)
class QwenBackendConfig:
    """Our Flax Qwen2.5-VL from a checkpoint folder (with tokenizer files), decoding greedily."""

    checkpoint: str = ""
    max_new_tokens: int = 1024
    dtype: str | None = None


@dataclasses.dataclass(frozen=True)
class CotConfig:
    """``affgrasp data cot``: chain-of-thought targets for the SFT cold start.

    ``data.image_size`` is the model's input square: images are sent at that size and the answers'
    coordinates are in it. ``rule_examples`` samples (drawn with ``seed``) get a reasoning written
    with their answer as a hint, and the rules are distilled from those. A written CoT that fails
    the checks or the verifier is corrected or written again, ``max_rounds`` times in all, then
    dropped. ``max_consecutive_failures`` requests failing in a row (after their retries) stop the
    run with the last error. ``limit`` > 0 takes the first ``limit`` entries of the subset.
    ``image_format`` is how images travel inside the messages. ``template_style`` ``brief`` makes
    the template backend write each reasoning step in a few words (a small model's completion budget).
    """

    data: DataConfig = dataclasses.field(default_factory=lambda: DataConfig(subset="synth_reasoning_train"))
    backend: BackendName = "template"
    template_style: TemplateStyle = "full"
    endpoint: EndpointConfig = dataclasses.field(default_factory=EndpointConfig)
    qwen: QwenBackendConfig = dataclasses.field(default_factory=QwenBackendConfig)
    rule_examples: int = 8
    max_rounds: int = 3
    max_consecutive_failures: int = 5
    limit: int = 0
    seed: int = 0
    image_format: Literal["png", "jpeg"] = "png"

    def __post_init__(self) -> None:
        if self.rule_examples < 1 or self.max_rounds < 1 or self.max_consecutive_failures < 1:
            raise ConfigError(
                "rule_examples, max_rounds and max_consecutive_failures must be >= 1, got "
                f"{self.rule_examples}, {self.max_rounds}, {self.max_consecutive_failures}"
            )
        if self.limit < 0 or self.data.image_size < 1:
            raise ConfigError(f"limit must be >= 0 and data.image_size >= 1, got {self.limit}, {self.data.image_size}")


# A quick look at what a backend writes: four samples, their rules from two.
register_preset(CotConfig, "smoke")(lambda: CotConfig(limit=4, rule_examples=2))
