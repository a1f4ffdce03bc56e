"""Running the models: images -> captions, prompts -> images, and the text -> image -> caption
loop a front end (the demo, ``gats-mm loop``) drives."""
