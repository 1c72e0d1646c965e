"""Workflows: one function per command, from files to files."""
