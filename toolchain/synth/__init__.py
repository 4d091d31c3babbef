"""Procedural traffic simulator that writes style-labelled drive logs (`sddt data synth`)."""
