"""How an episode becomes one prediction of the layer classifier: the choices of
``densetact evaluate --windows``.

They live here, below both of their readers: ``eval/predict.py`` cuts the windows, and the model card
(``policies/layer_classifier/model_card.py``) says which choice its test accuracy was measured with.
"""

WINDOWS = {
    "last": "from the window that ends at its last frame (the streaming detector's answer at the trial's end)",
    "first": "from the window that starts at its frame 0",
    "all": "the mean of windows every n_frames/2 frames",
}
