"""Tasks: language commands and the success predicates that score them."""
