"""Tables, figures, viewers and the runtime profile that the evaluation writes."""
