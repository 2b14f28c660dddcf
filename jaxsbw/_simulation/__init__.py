"""What users simulate and analyse on the engine: simulate, sweep and its results, scenarios and sharding, validation at the door, frequency response, roads and step-steer metrics."""
