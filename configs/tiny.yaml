# The smallest end-to-end run (tests, a smoke check): every stage with tiny sizes.
preset: tiny
name: tiny
victim: walker-walk-1
