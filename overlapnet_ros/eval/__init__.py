"""
Evaluation of loop-closure detection by the paper's protocol, with peer baselines.

``pipeline.EvaluationPipeline`` runs the steps, one module each: scoring, drift, ranking,
truth, accuracy, icp, loops; metrics, plots and report turn the results into the report.
"""
