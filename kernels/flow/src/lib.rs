//! Classical dense correspondence (the weights-free flow operator).
