"""OneStepFlowPolicy: a DiTX flow policy trained with RCAF + DTFC + CFM that acts with one network call.

The paper's training step (Algorithm 4) lives in `OneStepFlowPolicy.forward`; the losses themselves
are pure functions in `lerobot_onestep.losses`; the backbone is `lerobot_onestep.ditx.DiTX`.
"""

from __future__ import annotations

import copy
import logging
from collections import deque
from typing import NamedTuple

import torch
from torch import Tensor, nn

from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION

from . import losses
from .checkpoint import check_before_load, earlier_checkpoint_hint
from .configuration_onestep_flow import OneStepFlowConfig, flow_part_size
from .ditx import DiTX, DiTXModulation
from .encoders import ObservationEncoder
from .errors import CheckpointError, OneStepFlowConfigError
from .pointcloud import OBS_POINT_CLOUD

logger = logging.getLogger(__name__)

# ManiFlow samples its consistency start times from this grid (arXiv 2509.01819).
MANIFLOW_TIME_GRID = tuple(i / 10 for i in range(10))


def nonfinite_frames(batch: dict[str, Tensor], key: str, first_offset: int) -> str:
    """Where the NaN/inf of training tensor batch[key] (B, T, ...) come from, as " at dataset index i
    (episode e, frame f), ..." from the `index`, `episode_index` and `frame_index` LeRobot's dataset adds to
    every sample; "" when the batch does not carry them (inference). Step s of the window is the frame
    index + first_offset + s (the config's delta indices); padded steps are skipped when others are bad.
    """
    index = batch.get("index")
    value = batch[key]
    if not isinstance(index, Tensor) or value.ndim < 2 or index.shape[:1] != value.shape[:1]:
        return ""
    bad = ~torch.isfinite(value.reshape(*value.shape[:2], -1)).all(-1)  # (B, T)
    pad = batch.get(f"{key}_is_pad")
    if isinstance(pad, Tensor) and pad.shape == bad.shape:
        bad = torch.where((bad & ~pad.bool()).any(1, keepdim=True), bad & ~pad.bool(), bad)
    places = []
    for b in bad.any(1).nonzero().flatten().tolist():
        step = first_offset + int(bad[b].nonzero()[0])
        where = [f"episode {int(batch['episode_index'][b])}"] if isinstance(batch.get("episode_index"), Tensor) else []
        if isinstance(batch.get("frame_index"), Tensor):
            where.append(f"frame {int(batch['frame_index'][b]) + step}")
        place = f"index {int(index[b]) + step}" + (f" ({', '.join(where)})" if where else "")
        if place not in places:  # every sample whose window holds the bad frame points at it
            places.append(place)
    more = f" (+{len(places) - 5} more)" if len(places) > 5 else ""
    return f" at dataset {'; '.join(places[:5])}{more}"


@torch.no_grad()
def _copy_weights(target: nn.Module, source: nn.Module) -> None:
    """Copy `source`'s parameters and buffers into `target`'s, in place (an optimizer keeps its parameters)."""
    for mine, theirs in zip(target.state_dict().values(), source.state_dict().values(), strict=True):
        mine.copy_(theirs)


class OneStepFlowModel(nn.Module):
    """The velocity field v(x_t, t, dt, c): observation encoder + DiTX. The EMA teacher is a copy of it."""

    def __init__(self, config: OneStepFlowConfig):
        super().__init__()
        self.encoder = ObservationEncoder(config)
        self.ditx = DiTX(
            action_dim=config.action_feature.shape[0],
            horizon=config.horizon,
            dim_model=config.dim_model,
            n_layers=config.n_layers,
            n_heads=config.n_heads,
            mlp_ratio=config.mlp_ratio,
            dropout=config.dropout,
            timestep_embed_dim=config.timestep_embed_dim,
        )

    def encode(self, observation: dict[str, Tensor], cropped: bool = False) -> Tensor:
        """Conditioning tokens of an observation window; images are centre-cropped unless `cropped`."""
        return self.encoder(observation, cropped=cropped)

    def velocity(
        self, x: Tensor, t: Tensor, dt: Tensor, cond: Tensor, modulation: DiTXModulation | None = None
    ) -> Tensor:
        return self.ditx(x, t, dt, cond, modulation=modulation)


class ModulationCache(NamedTuple):
    """One entry of `OneStepFlowPolicy._constant_modulation`: the modulation and what it was computed from."""

    key: tuple
    params: tuple[nn.Parameter, ...]
    versions: tuple[tuple[int, int], ...]  # (_version, data_ptr) of each of `params`
    storages: tuple[Tensor, ...]  # their data then, held so that a replaced tensor's address is not reused
    modulation: DiTXModulation


class OneStepFlowPolicy(PreTrainedPolicy):
    """One-step generative visuomotor policy (RCAF + DTFC + CFM on a DiTX flow backbone)."""

    config_class = OneStepFlowConfig
    name = "onestep_flow"

    def __init__(self, config: OneStepFlowConfig, **kwargs):
        """`kwargs` (dataset_stats, dataset_meta from LeRobot's factory) are accepted and unused:
        normalisation happens in the processors."""
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = OneStepFlowModel(config)
        # The EMA teacher: same architecture, never optimised, updated in `update()`, saved with the
        # student in model.safetensors under "ema_model.".
        self.ema_model = copy.deepcopy(self.model)
        self.ema_model.requires_grad_(False)
        self.ema_model.eval()
        # Optimizer steps taken so far; drives the EMA warm-up and the DTFC curriculum, and is saved in
        # the state dict so a resumed run continues both.
        self.register_buffer("optimizer_step", torch.zeros((), dtype=torch.long))
        # Seed of the training noise (x0, t, spans). Each step's generator is seeded from (noise_seed,
        # optimizer_step, rank), so a resumed run draws the same noise as an uninterrupted one whatever
        # the data loader consumed from the global RNG. Drawn from the global RNG (lerobot-train seeds it).
        self.register_buffer("noise_seed", torch.randint(0, 2**62, (), dtype=torch.long))
        self._generators: dict[torch.device, torch.Generator] = {}
        # Two-stage distillation (`teacher_path`): the frozen teacher, loaded by the first training step. Kept
        # out of the module tree (not in the state dict, not moved by .to()): a saved student acts without it.
        self._dataset_stats = kwargs.get("dataset_stats")
        object.__setattr__(self, "_frozen_teacher", None)
        object.__setattr__(self, "_frozen_teacher_path", None)  # the checkpoint directory it was read from
        self._modulation_cache: ModulationCache | None = None  # 1-NFE acting's conditioning; see _constant_modulation
        self.reset()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *args, **kwargs):
        """LeRobot's loader, with a clear error when a Hub repo lacks config.json or model.safetensors.

        Offline, huggingface_hub reports a missing file only as "cannot find the requested files in the
        local cache"; this names the repo, the revision and the files. Pickles are never loaded.
        """
        from huggingface_hub.errors import EntryNotFoundError, LocalEntryNotFoundError

        # A broken config.json, a wrong "type" and (when lerobot-train resumes) a damaged training_state/
        # are named here: LeRobot's own errors for them do not name the file.
        config_file = check_before_load(pretrained_name_or_path, read_config=kwargs.get("config") is None)
        try:
            return super().from_pretrained(pretrained_name_or_path, *args, **kwargs)
        except OneStepFlowConfigError as err:
            where = config_file or f"config.json of {pretrained_name_or_path}"
            raise OneStepFlowConfigError(f"{where}: {err} Correct the field in that file.") from None
        except (EntryNotFoundError, LocalEntryNotFoundError) as err:
            revision = kwargs.get("revision") or "main"
            raise FileNotFoundError(
                f"Could not load onestep_flow from '{pretrained_name_or_path}' (revision {revision}): it needs "
                "config.json and model.safetensors (pickle checkpoints such as pytorch_model.bin are never "
                f"loaded), and at least one is not in the repo or the local Hub cache. ({err})"
            ) from err

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        """Load model.safetensors strictly: a key or shape that differs from the config is an error.

        LeRobot's default (strict=False) only logs missing keys, which would leave random weights in a
        policy about to drive a robot. Only the safetensors file is read (no pickle).
        """
        from safetensors.torch import load_file

        try:
            state = load_file(model_file, device="cpu")
        except Exception as err:  # corrupt or truncated file
            raise CheckpointError(
                f"Could not read the onestep_flow checkpoint {model_file}: {err}. The file is truncated or "
                f"corrupt.{earlier_checkpoint_hint(model_file)}"
            ) from None
        expected = model.state_dict()
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        mismatched = [
            f"{k}: checkpoint {tuple(state[k].shape)} vs config {tuple(expected[k].shape)}"
            for k in sorted(set(state) & set(expected))
            if state[k].shape != expected[k].shape
        ]
        if missing or unexpected or mismatched:
            def head(items: list[str]) -> str:
                return ", ".join(items[:5]) + (f" (+{len(items) - 5} more)" if len(items) > 5 else "")

            problems = [
                f"{label} {len(items)}: {head(items)}"
                for label, items in (("missing", missing), ("unexpected", unexpected), ("shape mismatches", mismatched))
                if items
            ]
            raise ValueError(
                f"The checkpoint {model_file} does not match its onestep_flow config: "
                + "; ".join(problems)
                + ". Was config.json edited, or saved by another policy or version?"
            )
        model.load_state_dict(state, strict=True)
        return model  # from_pretrained moves it to config.device

    def get_optim_params(self):
        return self.model.parameters()

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        """The Hub model card written by `push_to_hub` (method, config, data, benchmarks, citation)."""
        from .hub import make_model_card

        return make_model_card(
            self.config, dataset_repo_id, license=license, tags=tags, cfg=cfg, dataset_meta=dataset_meta
        )

    def reset(self):
        """Clear the observation and action queues; LeRobot calls this on every env reset."""
        self._obs_queues = {key: deque(maxlen=self.config.n_obs_steps) for key in self.model.encoder.input_keys}
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        self._last_action: Tensor | None = None

    def train(self, mode: bool = True):
        super().train(mode)
        self.ema_model.eval()  # the teacher always predicts deterministically
        return self

    # ========= EMA teacher =========

    def current_ema_decay(self) -> float:
        """EMA decay for the next update, with the warm-up min(beta, (1 + n) / (10 + n)) of diffusers' EMAModel."""
        n = int(self.optimizer_step.item())
        return min(self.config.ema_decay, (1 + n) / (10 + n))

    @torch.no_grad()
    def update(self) -> None:
        """After each optimizer step: theta_EMA <- beta theta_EMA + (1 - beta) theta (Algorithm 4, line 12)."""
        decay = self.current_ema_decay()
        ema_params = list(self.ema_model.parameters())
        params = [p.detach() for p in self.model.parameters()]
        torch._foreach_lerp_(ema_params, params, 1.0 - decay)
        for ema_buf, buf in zip(self.ema_model.buffers(), self.model.buffers(), strict=True):
            ema_buf.copy_(buf)
        self.optimizer_step += 1

    def training_generator(self, device: torch.device) -> torch.Generator:
        """The generator of this optimizer step's training noise on `device` (see `noise_seed`)."""
        device = torch.device(device)
        generator = self._generators.get(device)
        if generator is None:
            generator = self._generators[device] = torch.Generator(device=device)
        distributed = torch.distributed.is_available() and torch.distributed.is_initialized()
        rank = torch.distributed.get_rank() if distributed else 0
        step = int(self.optimizer_step.item())
        generator.manual_seed((int(self.noise_seed.item()) + 1_000_003 * step + 7919 * rank) % 2**63)
        return generator

    def consistency_target_weight(self) -> float:
        """The teacher target's share of the consistency target: min(1, step / the objective's warm-up steps)."""
        warmup = self.config.recipe.warmup_steps
        if warmup == 0:
            return 1.0
        return min(1.0, int(self.optimizer_step.item()) / warmup)

    def curriculum_alpha(self) -> float:
        """DTFC curriculum alpha_curr = min(1, step / freq_warmup_steps) in optimizer steps."""
        if self.config.freq_warmup_steps == 0:
            return 1.0
        return min(1.0, int(self.optimizer_step.item()) / self.config.freq_warmup_steps)

    # ========= two-stage distillation =========

    def consistency_teacher(self, device: torch.device) -> OneStepFlowModel:
        """The network that builds the consistency target: the EMA teacher, or with `teacher_path` the frozen
        finished checkpoint (loaded and checked on first use; see `lerobot_onestep.teacher`)."""
        if self.config.teacher_path is None:
            return self.ema_model
        if self._frozen_teacher is None:
            from . import teacher as frozen

            path = frozen.resolve_checkpoint(self.config.teacher_path)
            teacher_config = frozen.load_teacher_config(path, self.config)
            frozen.check_statistics(path, self._dataset_stats)
            model = OneStepFlowModel(self.config)
            model.load_state_dict(frozen.teacher_state(path, teacher_config), strict=True)
            model.requires_grad_(False).eval()
            object.__setattr__(self, "_frozen_teacher", model)
            object.__setattr__(self, "_frozen_teacher_path", path)
        return self._frozen_teacher.to(device)

    @torch.no_grad()
    def initialise_from_teacher(self, device: torch.device) -> None:
        """Copy the frozen teacher's weights into the student and its EMA (in place, so the optimizer keeps
        its parameters); done once, by the first optimizer step of a run with `teacher_path`."""
        teacher = self.consistency_teacher(device)
        for module in (self.model, self.ema_model):
            _copy_weights(module, teacher)
        logger.info("onestep_flow: student initialised from the teacher %s.", self._frozen_teacher_path)

    # ========= input checking =========

    def _observation_window(
        self, batch: dict[str, Tensor], reject_unknown: bool = False, check_finite: bool = True
    ) -> dict[str, Tensor]:
        """Pick the policy's inputs out of `batch` and give each a time axis of n_obs_steps.

        Accepts a window (B, n_obs_steps, *shape) or a single frame (B, *shape), which is repeated
        over the window as at the start of an episode. LeRobot's batching step adds a batch axis to
        state vectors and images only, so an unbatched point cloud (num_points, C) is a frame of batch 1.
        Non-observation keys (`task`, `action: None`, ...) are ignored. Missing keys, wrong shapes
        (a point cloud with another number of points included), inputs of different batch sizes and
        non-finite values raise a ValueError naming the key; with `reject_unknown`, so does an
        `observation.*` key the policy was not trained on (at inference that is a robot or env that
        differs from the training data). `check_finite=False` skips the NaN/inf check, for inputs checked
        already; the check costs one host sync for all inputs together.
        """
        if reject_unknown:
            unknown = [
                k for k in batch
                if k.startswith("observation.") and k not in self.config.input_features and not k.endswith("_is_pad")
            ]
            if unknown:
                raise ValueError(
                    f"onestep_flow got observation features it was not trained on: {sorted(unknown)} "
                    f"(configured inputs: {self.model.encoder.input_keys}). Remove them or rename them "
                    "to the training keys (e.g. with --rename_map)."
                )
        window, given = {}, {}
        n_obs = self.config.n_obs_steps
        for key in self.model.encoder.input_keys:
            if key not in batch or batch[key] is None:
                raise ValueError(
                    f"onestep_flow is missing input feature '{key}' (configured inputs: "
                    f"{self.model.encoder.input_keys}; batch keys: {sorted(batch)})."
                )
            value = batch[key]
            if not isinstance(value, Tensor):
                raise ValueError(f"Input feature '{key}' must be a tensor; got {type(value).__name__}.")
            shape = tuple(self.config.input_features[key].shape)
            if key == OBS_POINT_CLOUD and tuple(value.shape) == shape:
                value = value.unsqueeze(0)
            given[key] = value  # a single frame is checked before it is repeated over the window
            if value.ndim == len(shape) + 1 and tuple(value.shape[1:]) == shape:
                value = value.unsqueeze(1).expand(-1, n_obs, *shape)
            elif not (value.ndim == len(shape) + 2 and tuple(value.shape[1:]) == (n_obs, *shape)):
                raise ValueError(
                    f"Input feature '{key}' has shape {tuple(value.shape)}; expected (B, {n_obs}, "
                    f"{', '.join(map(str, shape))}) or (B, {', '.join(map(str, shape))})."
                )
            window[key] = value
        # A data-dependent check would split a compiled predict_action_chunk into several graphs;
        # under torch.compile, select_action has already checked the frame and checks the output.
        if check_finite and not torch.compiler.is_compiling():
            finite = torch.stack([torch.isfinite(value).all() for value in given.values()])
            if not finite.all():  # the one host sync; the loop below only runs to name the input
                for key, ok in zip(given, finite.tolist(), strict=True):
                    if not ok:
                        where = nonfinite_frames({**batch, key: window[key]}, key, 1 - n_obs)
                        fix = " Fix or drop those frames in the dataset." if where else ""
                        raise ValueError(f"Input feature '{key}' contains NaN or inf values{where}.{fix}")
        batch_sizes = {key: value.shape[0] for key, value in window.items()}
        if len(set(batch_sizes.values())) > 1:
            raise ValueError(f"onestep_flow's input features have different batch sizes: {batch_sizes}.")
        return window

    # ========= inference =========

    # Whether 1-NFE acting reuses its conditioning (`_constant_modulation`). A class-wide switch for the latency
    # benchmark, which times the chunk both ways; the actions are the same bit for bit either way.
    use_inference_cache: bool = True

    def _acting_model(self) -> OneStepFlowModel:
        return self.ema_model if self.config.use_ema_for_inference else self.model

    def _caches_modulation(self, ditx: DiTX) -> bool:
        """Whether this call may reuse a cached modulation: eval mode, no autograd, eager, switch on."""
        if torch.compiler.is_compiling():  # a compiled chunk traces the full path once and reuses the graph
            return False
        return self.use_inference_cache and not torch.is_grad_enabled() and not (self.training or ditx.training)

    def clear_inference_cache(self) -> None:
        """Drop the cached 1-NFE conditioning. Only needed after writing weights through `param.data`."""
        self._modulation_cache = None

    def _constant_modulation(self, ditx: DiTX, t: Tensor, dt: Tensor, query: tuple[float, float]) -> DiTXModulation:
        """`ditx.modulation(t, dt)` for t, dt filled with the values `query`, computed once per weight version.

        1-NFE acting only ever queries (t, dt) = (0, 1) ((0, 0) for a model trained without spans), so the time
        embedding and every block's adaLN-Zero shift, scale and gate (and the output layer's) are constants of
        the weights. One entry is kept; it is reused only when all of these are as when it was computed:
        - the DiTX module (the entry holds it, so its id cannot be reused), `query`, and t's batch size, dtype
          and device;
        - the numerics its matmuls ran under: autocast on that device (enabled, dtype) and the float32 matmul
          precision;
        - each parameter of `ditx.conditioning_modules()`: the same Parameter object, the same `_version`
          (PyTorch bumps it on every in-place write through the parameter or a view of it: optimizer steps,
          `update()`'s EMA lerp, `load_state_dict`'s copy, `_copy_weights`) and the same data pointer (a
          replaced tensor, as `.to()`, `.half()` or `load_state_dict(assign=True)` leave, has another address:
          the entry holds the old data, so the address cannot be reused).
        So no hook in `update`, `train`, `load_state_dict` or `_apply` is needed: a weight change PyTorch records
        misses the entry, which is then recomputed from this call's t and dt through the same code as the
        uncached path, so the actions are bitwise equal either way. `from_pretrained` builds a new policy. The
        one write the key cannot see is through `param.data` (hidden from the version counter by design): call
        `clear_inference_cache()` after one.
        """
        params = tuple(p for module in ditx.conditioning_modules() for p in module.parameters())
        device = t.device.type
        key = (
            ditx, query, tuple(t.shape), t.dtype, t.device,
            torch.is_autocast_enabled(device), torch.get_autocast_dtype(device), torch.get_float32_matmul_precision(),
        )
        versions = tuple((p._version, p.data_ptr()) for p in params)
        entry = self._modulation_cache
        if (
            entry is not None
            and entry.key == key
            and entry.versions == versions
            and all(mine is theirs for mine, theirs in zip(entry.params, params, strict=True))
        ):
            return entry.modulation
        modulation = ditx.modulation(t, dt)
        storages = tuple(p.detach() for p in params)
        self._modulation_cache = ModulationCache(key, params, versions, storages, modulation)
        return modulation

    def sample_chunk(self, window: dict[str, Tensor], noise: Tensor | None = None, num_steps: int | None = None) -> Tensor:
        """Generate a full action chunk (B, horizon, action_dim) by Euler integration from noise.

        With num_steps = 1 this is the paper's single-step inference x1 = x0 + v(x0, t=0, dt=1, c): one
        DiTX call. With N steps it takes N Euler steps of span 1/N. A model trained without the
        span-conditioned consistency branch never saw dt > 0, so it is queried at dt = 0.
        """
        return self.sample_path(window, noise, num_steps)[-1]

    def sample_path(
        self, window: dict[str, Tensor], noise: Tensor | None = None, num_steps: int | None = None
    ) -> list[Tensor]:
        """The states of `sample_chunk`'s integration, in normalised action units: [x_0 (the noise),
        x_{1/N}, ..., x_1 (the chunk)], N + 1 tensors of shape (B, horizon, action_dim)."""
        model = self._acting_model()
        num_steps = self.config.num_inference_steps if num_steps is None else num_steps
        cond = model.encode(window)
        b = cond.shape[0]
        shape = self._chunk_shape(b)
        if noise is None:
            x = self._draw_noise(b, cond.device, cond.dtype)
        else:
            if tuple(noise.shape) != shape:
                raise ValueError(f"noise has shape {tuple(noise.shape)}; expected {shape}.")
            x = noise.to(device=cond.device, dtype=cond.dtype)
        step = 1.0 / num_steps
        span = step if self.config.uses_consistency else 0.0
        dt = torch.full((b,), span, device=cond.device)
        # At NFE 1 the one query is (0, span): its conditioning is a constant of the weights. N > 1 steps and
        # training compute it every call.
        cached = num_steps == 1 and self._caches_modulation(model.ditx)
        path = [x]
        for i in range(num_steps):
            t = torch.full((b,), i * step, device=cond.device)
            modulation = self._constant_modulation(model.ditx, t, dt, (i * step, span)) if cached else None
            x = x + step * model.velocity(x, t, dt, cond, modulation=modulation)
            path.append(x)
        return path

    @torch.no_grad()
    def predict_action_chunk(
        self, batch: dict[str, Tensor], noise: Tensor | None = None, check_finite: bool = True
    ) -> Tensor:
        """The next `n_action_steps` actions (B, n_action_steps, action_dim), normalised.

        `batch` holds a window of observations (B, n_obs_steps, ...) or a single frame (B, ...).
        `check_finite=False` skips the observations' NaN/inf check (a host sync), for a caller that made it:
        `select_action` checks every frame as it enters the queues.
        """
        chunk = self.sample_chunk(self._observation_window(batch, check_finite=check_finite), noise=noise)
        return chunk[:, : self.config.n_action_steps]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """One action (B, action_dim) per call; the network runs once every `n_action_steps` calls."""
        frame = self._observation_window(batch, reject_unknown=True)  # validates; each (B, n_obs, ...)
        started = {len(queue[-1]) for queue in self._obs_queues.values() if queue}
        batch_size = next(iter(frame.values())).shape[0]
        if started and batch_size not in started:
            raise ValueError(
                f"select_action got a batch of {batch_size} observations, but this episode started with "
                f"{started.pop()}; call policy.reset() when the number of environments changes (the policy "
                "keeps each env's observation history and queued actions across calls)."
            )
        for key, value in frame.items():
            queue = self._obs_queues[key]
            latest = value[:, -1]
            while len(queue) < queue.maxlen - 1:
                queue.append(latest)
            queue.append(latest)
        if len(self._action_queue) == 0:
            window = {key: torch.stack(list(queue), dim=1) for key, queue in self._obs_queues.items()}
            chunk = self.predict_action_chunk(window, noise=noise, check_finite=False)
            if not torch.isfinite(chunk).all():
                chunk = self._handle_nonfinite(chunk)
            self._action_queue.extend(chunk.transpose(0, 1))
        action = self._action_queue.popleft()
        self._last_action = action
        return action

    def _chunk_shape(self, batch_size: int) -> tuple[int, int, int]:
        return (batch_size, self.config.horizon, self.config.action_feature.shape[0])

    def _draw_noise(self, batch_size: int, device: torch.device, dtype: torch.dtype | None = None) -> Tensor:
        """Acting noise x0 of standard deviation `noise_scale`, one chunk per batch element."""
        return self.config.noise_scale * torch.randn(self._chunk_shape(batch_size), device=device, dtype=dtype)

    def _handle_nonfinite(self, chunk: Tensor) -> Tensor:
        message = "onestep_flow produced a non-finite action chunk (NaN or inf)"
        if self.config.on_nonfinite_action == "hold" and self._last_action is not None:
            logger.error("%s; holding the last finite action (on_nonfinite_action='hold').", message)
            return self._last_action.unsqueeze(1).expand_as(chunk).clone()
        raise RuntimeError(
            f"{message}; refusing to send it to the robot. Check the checkpoint and the observation "
            f"statistics (on_nonfinite_action={self.config.on_nonfinite_action!r})."
        )

    # ========= training (Algorithm 4) =========

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        """One training step's loss L_RCAF + L_CFM + lambda_freq * alpha_curr * L_DTFC (+ the default objective's
        energy score) and diagnostics."""
        cfg = self.config
        recipe = cfg.recipe
        window = self._observation_window(batch)
        if ACTION not in batch:
            raise ValueError(f"onestep_flow.forward needs '{ACTION}' in the batch; got keys {sorted(batch)}.")
        x1 = batch[ACTION]
        expected = (cfg.horizon, cfg.action_feature.shape[0])
        if x1.ndim != 3 or tuple(x1.shape[1:]) != expected:
            raise ValueError(f"'{ACTION}' has shape {tuple(x1.shape)}; expected (B, {expected[0]}, {expected[1]}).")
        if not torch.isfinite(x1).all():
            where = nonfinite_frames(batch, ACTION, 0)
            fix = " Fix or drop those frames in the dataset." if where else ""
            raise ValueError(f"'{ACTION}' contains NaN or inf values{where}.{fix}")
        b = x1.shape[0]
        # lerobot-train keeps an epoch's last, partial batch (drop_last=False): a batch too small to split
        # into a flow part (>= 2 samples for CFM's in-batch negatives) and a consistency part trains the
        # flow part only, with plain flow matching below 2 samples, instead of ending the run.
        undersized = b < cfg.min_batch_size()
        use_consistency = cfg.uses_consistency and not undersized
        use_cfm = cfg.uses_cfm and b >= 2
        if undersized:
            logger.warning(
                "onestep_flow: a batch of %d samples is too small to split (flow_batch_ratio=%s, min %d); "
                "training its flow part only this step.",
                b,
                cfg.flow_batch_ratio,
                cfg.min_batch_size(),
            )
        pad = batch.get(f"{ACTION}_is_pad")
        valid = torch.ones(x1.shape[:2], dtype=torch.bool, device=x1.device) if pad is None else ~pad.bool()
        device = x1.device

        # 0. Two-stage distillation starts from the finished teacher's weights.
        if cfg.teacher_path is not None and int(self.optimizer_step.item()) == 0 and self.training:
            self.initialise_from_teacher(device)

        # 1. Encode observations once; every student call below reuses these tokens. Images are cropped once,
        # so the teacher's target below is built from the same view as the prediction it supervises.
        gen = self.training_generator(device)
        window = self.model.encoder.crop(window, random=self.training, generator=gen)
        cond = self.model.encode(window, cropped=True)
        x0 = torch.randn(x1.shape, generator=gen, device=device, dtype=x1.dtype)

        # 2. Partition the batch into the flow part (F) and the consistency part (C).
        n_flow = flow_part_size(b, cfg.flow_batch_ratio) if use_consistency else b
        flow, cons = slice(0, n_flow), slice(n_flow, b)
        x0_f, x1_f, valid_f = x0[flow], x1[flow], valid[flow]
        v_true_f = x1_f - x0_f

        # 3. Flow part: x_a on the OT path at t_a ~ U[0, 1]; DTFC's x_b on the same path at t_b.
        t_a = torch.rand(n_flow, generator=gen, device=device)
        x_a = (1 - t_a)[:, None, None] * x0_f + t_a[:, None, None] * x1_f
        inputs_x, inputs_t, inputs_dt, inputs_cond = [x_a], [t_a], [torch.zeros_like(t_a)], [cond[flow]]
        if cfg.uses_dtfc:
            t_b = torch.rand(n_flow, generator=gen, device=device)
            x_b = x_a + (t_b - t_a)[:, None, None] * v_true_f
            inputs_x.append(x_b), inputs_t.append(t_b), inputs_dt.append(torch.zeros_like(t_b))
            inputs_cond.append(cond[flow])

        # 4. Consistency part: the teacher's target for the span-conditioned velocity (Algorithm 1).
        # (No extra key in `info` for it: lerobot-train reduces its metrics across ranks by name.)
        info: dict[str, float] = {}
        n_energy = 0
        if use_consistency:
            x0_c, x1_c = x0[cons], x1[cons]
            n_cons = b - n_flow
            teacher_model = self.consistency_teacher(device)
            with torch.no_grad():
                teacher_cond = teacher_model.encode({k: v[cons] for k, v in window.items()}, cropped=True)

            def teacher(x: Tensor, t: Tensor, dt: Tensor) -> Tensor:
                return teacher_model.velocity(x, t, dt, teacher_cond)

            if recipe.target == "rcaf":
                span = cfg.dt_min + (1 - cfg.dt_min) * torch.rand(n_cons, generator=gen, device=device)
                t_s = (1 - span) * torch.rand(n_cons, generator=gen, device=device)
                # Query coverage: a share of the part sits exactly at (t_s, span) = (0, 1), the only point
                # 1-NFE inference queries (uniform spans and starts reach it with probability 0).
                at_query = torch.rand(n_cons, generator=gen, device=device) < recipe.query_fraction
                span = torch.where(at_query, torch.ones_like(span), span)
                t_s = torch.where(at_query, torch.zeros_like(t_s), t_s)
                rcaf = losses.rcaf_target(
                    teacher,
                    x0_c,
                    x1_c,
                    t_s,
                    span,
                    anchor_ratio=cfg.anchor_ratio,
                    recursive_steps=cfg.tail_steps,
                    residual_clamp=cfg.residual_clamp,
                    anchor=recipe.anchor,
                    form=recipe.form,
                    tail=recipe.tail,
                )
                x_s, v_target_c = rcaf.x_start, rcaf.v_target
                if rcaf.xi is not None:
                    xi_abs = rcaf.xi.abs()
                    info["rcaf_xi_max"] = xi_abs.max().item()
                    info["rcaf_xi_clamped_frac"] = (xi_abs >= cfg.residual_clamp).float().mean().item()
                if recipe.anchor != "data":
                    # How far the teacher's marginal velocity is from the sample's own OT velocity: the
                    # part of x1 the paper's anchor would have carried into the tail.
                    info["rcaf_anchor_gap_rms"] = (rcaf.v_anchor - (x1_c - x0_c)).square().mean().sqrt().item()
                info["rcaf_target_rms"] = v_target_c.square().mean().sqrt().item()
            else:
                grid = torch.tensor(MANIFLOW_TIME_GRID, device=device)
                t_s = grid[torch.randint(len(grid), (n_cons,), generator=gen, device=device)]
                span = torch.rand(n_cons, generator=gen, device=device)
                x_s, v_target_c = losses.maniflow_target(teacher, x0_c, x1_c, t_s, span)
            if recipe.warmup_steps:
                # Warm-up: a young teacher's target is noise that the shared network also fits; start from the
                # sample's OT velocity (what 1-NFE flow matching learns) and hand over to the teacher.
                target_weight = self.consistency_target_weight()
                v_target_c = torch.lerp(x1_c - x0_c, v_target_c, target_weight)
                info["consistency_target_weight"] = target_weight
            cond_c = cond[cons]
            if cfg.uses_energy:
                # The energy score's chunks: each observation of the part again, from `energy_draws` fresh noise
                # draws at the query point (0, 1), drawn last so that the rest of the step is the same with the
                # term or without it. Their student rows follow the part's in the one batched call.
                n_energy = n_cons * recipe.energy_draws
                repeat = torch.arange(n_cons, device=device).repeat_interleave(recipe.energy_draws)
                x0_e = torch.randn((n_energy, *x1.shape[1:]), generator=gen, device=device, dtype=x1.dtype)
                cond_c = torch.cat([cond_c, cond_c[repeat]])
                x_s = torch.cat([x_s, x0_e])
                t_s = torch.cat([t_s, torch.zeros(n_energy, device=device)])
                span = torch.cat([span, torch.ones(n_energy, device=device)])
            inputs_x.append(x_s), inputs_t.append(t_s), inputs_dt.append(span), inputs_cond.append(cond_c)

        # 5. All student calls (t_a, t_b, t_s) as one batched DiTX call.
        v_all = self.model.velocity(
            torch.cat(inputs_x), torch.cat(inputs_t), torch.cat(inputs_dt), torch.cat(inputs_cond)
        )
        v_a = v_all[:n_flow]

        # 6. Losses (Eq. 12): L_RCAF + L_CFM + lambda_freq * alpha_curr * L_DTFC.
        if use_cfm:
            loss_flow = losses.cfm_loss(v_a, v_true_f, margin=cfg.cfm_margin, weight=cfg.cfm_weight, valid=valid_f)
            with torch.no_grad():
                l_pos, l_neg = losses.cfm_terms(v_a, v_true_f, valid=valid_f)
            info["cfm_l_neg_mean"] = l_neg.mean().item()
            info["cfm_hinge_active_frac"] = (l_neg < cfg.cfm_margin).float().mean().item()
        else:
            loss_flow = losses.flow_matching_loss(v_a, v_true_f, valid=valid_f)
        total = loss_flow
        info["loss_flow"] = loss_flow.item()

        if cfg.uses_dtfc:
            v_b = v_all[n_flow : 2 * n_flow]
            loss_dtfc = losses.dtfc_loss(
                v_a, v_b, t_a, t_b, focal_alpha=cfg.focal_alpha, mask_sigma=cfg.mask_sigma, valid=valid_f
            )
            alpha_curr = self.curriculum_alpha()
            total = total + cfg.freq_weight * alpha_curr * loss_dtfc
            info["loss_dtfc"] = loss_dtfc.item()
            info["dtfc_alpha_curr"] = alpha_curr

        if use_consistency:
            v_s = v_all[n_flow * (2 if cfg.uses_dtfc else 1) :]
            if n_energy:
                # One-step chunks x0 + 1 * v(x0, 0, 1), per observation, against its demonstrated chunk.
                shape = (n_cons, recipe.energy_draws, *x1.shape[1:])
                student_chunks = (x0_e + v_s[n_cons:]).reshape(shape)
                loss_energy = losses.energy_distance(student_chunks, x1[cons][:, None], valid=valid[cons])
                total = total + recipe.energy_weight * loss_energy
                info["loss_energy"] = loss_energy.item()
                v_s = v_s[:n_cons]
            loss_cons = losses.rcaf_loss(v_s, v_target_c, valid=valid[cons], distance=recipe.consistency_loss)
            total = total + loss_cons
            info[f"loss_{recipe.target}"] = loss_cons.item()

        low, high = losses.spectral_relative_error(v_a.detach(), v_true_f, valid=valid_f)
        info["spec_rel_err_low"] = low.item()
        info["spec_rel_err_high"] = high.item()
        info["loss_total"] = total.item()
        return total, info
