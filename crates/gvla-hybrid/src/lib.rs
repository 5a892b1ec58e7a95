//! The online hybrid policy: one prefill, governor score, route to fast or slow, anytime fallback under a deadline.
