"""The paper's baselines (Experiments, "Baseline Comparison") as configs of shared parts.

Each of them learns task inference and control jointly on the target body, from the body's own
observation and the task reward ``-|target - Phi_u(s)|`` that :class:`envs.base.TaskEnv` already
gives:

- PEARL (Rakelly et al. 2019): a permutation-invariant context encoder whose per-transition
  Gaussian factors multiply into the posterior ``q(z | c)`` (:mod:`remap_jax.baselines.pearl`),
  a KL to ``N(0, I)``, and SAC on ``(s, z)``;
- RL2 (Duan et al. 2016): a recurrent policy over ``(s, a, r, done)`` whose hidden state
  carries across the episodes of a trial and resets between trials, with no explicit task
  variable, learned by recurrent PPO (:mod:`remap_jax.baselines.rl2`);
- CEMRL (Bing et al. 2022) and MELTS: the meta stage's GRU encoder and decoder with a
  Gaussian-mixture prior of a fixed number of components (``dpmm.prior = "gmm"``) and with the
  Dirichlet-process mixture (``"dpmm"``), trained on the body, SAC acting on the body directly
  (:mod:`remap_jax.baselines.latent`).

PEARL, CEMRL and MELTS share one loop and one scorer (:mod:`remap_jax.baselines.context`).

Each is scored by the deployment protocol's draws and :func:`remap_jax.deploy.summarize`
(its ``make_eval``; ``experiments/baseline_train.py``), so that ``compare.py`` sets it beside
ReMAP.
"""
