"""h2g_points.train"""
