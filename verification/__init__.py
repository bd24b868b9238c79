"""Verification: measure the paper's stability and constraint claims, never assume them.

Sign convention, stated once: every constraint is written g(x) <= 0 and its *margin* is -g(x)
(positive = satisfied, negative = violated by that much).
"""
