"""CoT-RL (paper sec. 3.3): propose, describe, score, update.

- ``quantize``: actions [..., T, 7] -> symbols of a fixed primitive vocabulary (eq. 7).
- ``summarizer``: symbols -> a short past-tense text (symbol encoder + T5 decoder; eqs. 8-9).
- ``reward``: CLIPScore with a frozen phi (eq. 10) + a weighted task term; phi's training.
- ``ppo``: GAE, clipped surrogate (eq. 11), value loss, entropy bonus, the optimiser.
- ``beam``: K candidate action sequences by beam search, imagined or in batched MJX worlds.
- ``train_step``: rollout -> beam -> quantize -> summarize -> reward -> PPO in one jit.

Submodules are imported explicitly (``from svm_jax.cotrl import beam``).
"""
