"""Result containers, the run store and plots."""
