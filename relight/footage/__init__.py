"""Relight captured footage of a trained object: frames registered to the run's reconstruction
(`register`), relit per frame with the recovered materials (`shade`), read and written as
video or frames (`frames`), resumable and spread over processes or Ray (`pipeline`)."""
