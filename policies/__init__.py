"""Navigation policies: mock LLM policies for tests, scripted/random text policies, learned agents."""
