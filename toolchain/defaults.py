"""The planning call's defaults as deployed, one copy for every module (and importable without torch,
so the command line stays quick to start): K sampled candidates and the DDIM step count."""

CANDIDATES = 16      # K, the sampled candidates per planning call: every planner's and the quantizer's default
DDIM_STEPS = 15      # the deployable's DDIM step count: the default of every DDIM sampler and planner
