"""The `pathfarm` console script. The domain lives in `services`; this package only
parses arguments, shows progress and calls into services, api and workers."""
