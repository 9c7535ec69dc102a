"""Navigation policies: mock LLM policies for tests, scripted and random text policies, agents."""
