"""Pommerman's team (thesis 3.1.4.3, 4.3.1.4-5): a pair of controllers playing as one team
(`team`) and what the pair's stages play and count (`pair`; the stages' loops are `train_pair` in
controller.py and `test_pair` in test.py)."""
