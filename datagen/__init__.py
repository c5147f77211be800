"""dcorr.datagen: turn videos, image folders and scenes into two-view correspondence samples.

Data flows one way: source → frames → pairs → per-frame features → matcher → filter → labels → writer.
"""
