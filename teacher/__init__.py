"""The SDD Planner network (paper section IV) and its training recipe.

Knows nothing about students or quantization.
"""
