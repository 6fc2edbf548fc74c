tracker:
  adaptive_spread: 0.0
