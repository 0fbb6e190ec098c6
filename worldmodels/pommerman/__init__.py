"""Pommerman's team (thesis 3.1.4.3, 4.3.1.4-5): a pair of controllers playing as one team (`team`)
and the controller and test stages' team parts (`team_stages`)."""
