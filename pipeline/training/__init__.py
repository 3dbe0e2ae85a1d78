"""Training machinery shared by the trainers: the run loop, schedules, concurrent runs, background evaluation."""
