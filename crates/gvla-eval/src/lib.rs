//! Routing evaluation: every strategy of Table I on a scored-decision table, metrics, reports and plots.
