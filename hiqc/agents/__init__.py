"""One file per method; the registry (`hiqc.registry`) maps method names to these classes."""
