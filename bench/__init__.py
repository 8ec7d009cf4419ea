"""Every `freezeframe bench ...`: measurements of speed and accuracy, never part of the pipeline."""
