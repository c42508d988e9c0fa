"""Gradient-based tuning of the controller's gains through the closed loop, and its baselines.

The package imports nothing (``import tuning`` has no side effect); import the names from their
modules. The public ones (docs/api.md, ``experiments/api_reference.py``):

  tuning.train             TuneConfig, tune, TuneResult, tune_with_restarts, never_escaped,
                           tune_population, PopulationResult, member_configs, Plateau, PlateauState,
                           make_problem, Problem, TrainState, initial_state, train_step, validate,
                           apply_validation, redraws_in_block, within_authority_samples, member_mesh,
                           population_training_loss, population_validation_cost
  tuning.objective         ObjectiveConfig, robust_loss, population_loss, CostTerms, sample_costs,
                           aggregate, batch_rollout, sim_for
  tuning.optimizer         OptimizerConfig
  tuning.parameterization  tunable_fields, to_raw, from_raw
  tuning.report            evaluate, summarize, compare, report_markdown, worse_than_start
  tuning.cmaes             run_cmaes, CMAResult (needs ``cma``)
  tuning.cmaes_jax         run_cmaes_jax, default_popsize (needs ``evosax``)
  tuning.pareto            pareto_front, ParetoResult, dominated, geometric_factors
  tuning.progress          ProgressBar

``python -m tuning`` is the command line (``tuning/__main__.py``).
"""
