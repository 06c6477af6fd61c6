"""The simulated closed loop end to end: `objservo sim SCENARIO --out DIR` and its scorer."""
