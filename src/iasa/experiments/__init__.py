"""Sweeps over pilots x methods x settings x seeds: resumable, local or on Ray."""
