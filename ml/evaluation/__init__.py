"""Evaluating trained policies: closed-loop rollouts in Drake, one per test configuration (`rollouts`), and their
summaries, success rates with Wilson intervals and success maps (`success_map`).
"""
