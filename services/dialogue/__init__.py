"""The dialogue service: words and speaks questions, collects answers."""
