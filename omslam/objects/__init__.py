"""Object observations (NOCs, scales, symmetries), their sources, sampling, filtering and matching."""
