"""Record: tap key expressions into self-describing MCAP files; ``sarbot info`` summarizes them."""
