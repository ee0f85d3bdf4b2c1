"""Checkpoints: the on-disk form of training runs and bundles, and the public way to load them.

A run (or bundle) holds one directory per training stage:

    STAGE/config.json       the config sections the stage was trained with
    STAGE/checkpoints/N/    orbax: params, optimizer state and data position (a training
                            checkpoint), or params alone (`save_params`: what a bundle ships)

and a bundle may add `policy.json`, the policy settings validated for it (`bundled_policy`).

Two registries make the format open to other methods without branches here:

- `STAGES`: stage name -> `Stage`, what its checkpoint holds (how to build its model(s) from the
  config) and how it relates to the other stages. FFAN's stages are registered in `store`.
- `METHODS`: method name -> policy loader, used by `load_policy`. FFAN's methods are
  registered in `methods`.

The FabricFlowNet baseline adds its stages and its method on `import ffan_jax.baselines.ffn`.

The package is two modules: `store` (the stages and the orbax checkpoints) and `methods` (the
bundle's policy settings, the methods and their loaders); both are re-exported here.
"""

from ffan_jax.checkpoints.methods import (
    BUNDLED_POLICY_FIELDS,
    CAMERA_ONLY_FIELDS,
    CAMERA_POLICY_FIELDS,
    METHODS,
    bundled_policy,
    camera_policy_settings,
    load_flow_and_picks,
    load_policy,
    register_method,
)
from ffan_jax.checkpoints.store import (
    STAGES,
    Stage,
    build_stage,
    flow_stages,
    load_trained,
    manager,
    one_model,
    params_only,
    pick_pair,
    register_stage,
    restore_params,
    restore_state,
    save_params,
    save_state,
    stage_info,
)

__all__ = [
    "BUNDLED_POLICY_FIELDS",
    "CAMERA_ONLY_FIELDS",
    "CAMERA_POLICY_FIELDS",
    "METHODS",
    "STAGES",
    "Stage",
    "build_stage",
    "bundled_policy",
    "camera_policy_settings",
    "flow_stages",
    "load_flow_and_picks",
    "load_policy",
    "load_trained",
    "manager",
    "one_model",
    "params_only",
    "pick_pair",
    "register_method",
    "register_stage",
    "restore_params",
    "restore_state",
    "save_params",
    "save_state",
    "stage_info",
]
